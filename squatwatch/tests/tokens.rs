//! `squatwatch token`: tokens created, listed and revoked by the real binary on the
//! database directly, as the first admin does; checked against the database itself
//! (only the secret's SHA-256 is stored) and its lookup (`db::tokens::authenticate`).

mod common;

use std::process::{Command, Output};

use common::BIN;

fn token(db_url: &str, args: &[&str]) -> Output {
    Command::new(BIN)
        .arg("token")
        .args(args)
        .env("DATABASE_URL", db_url)
        .output()
        .expect("squatwatch runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[tokio::test]
async fn tokens_are_created_listed_and_revoked_and_only_their_hash_is_stored() {
    let db = db::testing::TestDb::new().await.expect("test database");
    let out = token(
        &db.url,
        &["create", "--role", "admin", "--label", "first admin"],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let secret = text(&out.stdout).trim().to_owned();
    assert!(secret.starts_with("swt_"), "{secret}");
    let sha = server::auth::secret_sha256(&secret);

    // The database holds the SHA-256, and the secret nowhere.
    let stored: Vec<Vec<u8>> = sqlx::query_scalar("SELECT secret_sha256 FROM api_token")
        .fetch_all(&db.pool)
        .await
        .expect("query");
    assert_eq!(stored, vec![sha.to_vec()]);
    let rows: String = sqlx::query_scalar("SELECT string_agg(t::text, ' ') FROM api_token t")
        .fetch_one(&db.pool)
        .await
        .expect("query");
    assert!(!rows.contains(&secret[4..]), "{rows}");

    // The secret authenticates as the admin it was made for; the use is recorded.
    let t = db::tokens::authenticate(&db.pool, &sha)
        .await
        .expect("lookup")
        .expect("a usable token");
    assert_eq!(
        (t.role, t.label.as_str(), t.created_by.as_str()),
        (db::tokens::Role::Admin, "first admin", "cli")
    );
    assert!(t.last_used_at.is_some());
    assert!(
        db::tokens::authenticate(&db.pool, &server::auth::secret_sha256("swt_guess"))
            .await
            .expect("lookup")
            .is_none()
    );

    // Listed with its role and label, without the secret.
    let out = token(&db.url, &["list"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let listed = text(&out.stdout);
    let row = listed.lines().nth(1).expect("one token");
    assert!(
        row.starts_with(&format!("{}\tadmin\tfirst admin\t", t.id)),
        "{listed}"
    );
    assert!(!listed.contains(&secret[4..]), "{listed}");

    // Revoked: refused from then on, and listed as revoked.
    let out = token(&db.url, &["revoke", &t.id.to_string()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        db::tokens::authenticate(&db.pool, &sha)
            .await
            .expect("lookup")
            .is_none()
    );
    let listed = text(&token(&db.url, &["list"]).stdout);
    assert!(
        !listed.lines().nth(1).expect("row").ends_with("\t-"),
        "{listed}"
    );

    // Expired: a token of a few milliseconds is refused once they have passed.
    let out = token(
        &db.url,
        &[
            "create",
            "--role",
            "viewer",
            "--label",
            "brief",
            "--expires-days",
            "0.0000001",
        ],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    std::thread::sleep(std::time::Duration::from_millis(50));
    let brief = server::auth::secret_sha256(text(&out.stdout).trim());
    assert!(
        db::tokens::authenticate(&db.pool, &brief)
            .await
            .expect("lookup")
            .is_none()
    );

    // Bad input names the option, and nothing is created.
    for (args, names) in [
        (&["create", "--role", "root", "--label", "x"][..], "--role"),
        (
            &["create", "--role", "viewer", "--label", " "][..],
            "--label",
        ),
        (
            &[
                "create",
                "--role",
                "viewer",
                "--label",
                "x",
                "--expires-days",
                "0",
            ][..],
            "--expires-days",
        ),
        (&["revoke", "999999"][..], "no token 999999"),
    ] {
        let out = token(&db.url, args);
        assert!(!out.status.success(), "{args:?}");
        assert!(
            text(&out.stderr).contains(names),
            "{args:?}: {}",
            text(&out.stderr)
        );
    }
    let n: i64 = sqlx::query_scalar("SELECT count(*) FROM api_token")
        .fetch_one(&db.pool)
        .await
        .expect("count");
    assert_eq!(n, 2);
}
