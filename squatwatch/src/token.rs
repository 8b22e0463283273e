//! `squatwatch token create|list|revoke`: API tokens on the database directly, for the
//! first admin (`docs/access.md`). A secret is printed once, to standard output, and
//! only its SHA-256 is stored.

use anyhow::{Context, bail};
use chrono::{Duration, Utc};
use db::tokens::{self, NewToken};

use crate::commands::resolve_database;
use crate::config::{TokenAction, TokenArgs};

/// Longest label, characters (the schema's bound).
const MAX_LABEL_CHARS: usize = 100;

pub async fn run(a: TokenArgs) -> anyhow::Result<()> {
    if let TokenAction::Create {
        label,
        expires_days,
        ..
    } = &a.action
    {
        let n = label.trim().chars().count();
        if n == 0 || n > MAX_LABEL_CHARS || label.chars().any(char::is_control) {
            bail!("--label must be 1 to {MAX_LABEL_CHARS} characters without control characters");
        }
        if let Some(d) = expires_days
            && !(d.is_finite() && *d > 0.0 && *d <= 36_500.0)
        {
            bail!("--expires-days must be a number of days in (0, 36500], got {d}");
        }
    }
    let (url, _pg) = resolve_database(&a.store).await?;
    let pool = db::connect(&url, 2)
        .await
        .context("cannot open the database")?;
    match a.action {
        TokenAction::Create {
            role,
            label,
            expires_days,
        } => {
            let secret = server::auth::mint_secret();
            let expires_at = expires_days.map(|d| {
                #[allow(clippy::cast_possible_truncation)]
                let ms = (d * 86_400_000.0).round() as i64;
                Utc::now() + Duration::milliseconds(ms)
            });
            let t = tokens::create(
                &pool,
                &NewToken {
                    label: label.trim(),
                    role,
                    secret_sha256: server::auth::secret_sha256(&secret),
                    created_by: "cli",
                    expires_at,
                },
            )
            .await?;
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
