//! `squatwatch token create|list|revoke`: API tokens on the database directly, for the
//! first admin (`docs/access.md`). A secret is printed once, to standard output, and
//! only its SHA-256 is stored.

use anyhow::{Context, bail};
use chrono::Utc;
use db::tokens;

use crate::commands::resolve_database;
use crate::config::{TokenAction, TokenArgs};

pub async fn run(a: TokenArgs) -> anyhow::Result<()> {
    // Checked before the database is opened (which may start the embedded cluster).
    let mut expires_at = None;
    if let TokenAction::Create {
        label,
        expires_days,
        ..
    } = &a.action
    {
        tokens::check_label(label).map_err(|e| anyhow::anyhow!("--label: {e}"))?;
        expires_at = expires_days
            .map(tokens::expiry_after_days)
            .transpose()
            .map_err(|e| anyhow::anyhow!("--expires-days: {e}"))?;
    }
    let (url, _pg) = resolve_database(&a.store).await?;
    let pool = db::connect(&url, 2)
        .await
        .context("cannot open the database")?;
    match a.action {
        TokenAction::Create { role, label, .. } => {
            let (t, secret) =
                server::auth::issue(&pool, label.trim(), role, "cli", expires_at).await?;
            eprintln!(
                "token {} ({}, {:?}) created; its secret, shown only now:",
                t.id,
                t.role.as_str(),
                t.label
            );
            println!("{secret}");
        }
        TokenAction::List => {
            println!(
                "id\trole\tlabel\tcreated_at\tcreated_by\texpires_at\tlast_used_at\trevoked_at"
            );
            let at =
                |t: Option<chrono::DateTime<Utc>>| t.map_or("-".to_owned(), |t| t.to_rfc3339());
            for t in tokens::list(&pool).await? {
                println!(
                    "{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}",
                    t.id,
                    t.role.as_str(),
                    t.label,
                    t.created_at.to_rfc3339(),
                    t.created_by,
                    at(t.expires_at),
                    at(t.last_used_at),
                    at(t.revoked_at)
                );
            }
        }
        TokenAction::Revoke { id } => match tokens::revoke(&pool, id).await? {
            Some(t) => eprintln!("token {} ({:?}) revoked", t.id, t.label),
            None => bail!("there is no token {id}"),
        },
    }
    Ok(())
}
