//! One computation of a set of Green's functions at a time per key, across every
//! worker: a session advisory lock on the key (`hashtextextended('green:' || key)`; a
//! collision only serialises two keys). Session-level rather than in a transaction: a
//! computation may take seconds and holds no rows, and no transaction stays open over
//! it.

use sqlx::Postgres;
use sqlx::pool::PoolConnection;

use crate::{DbError, PgPool};

/// A held lock. [`KeyLock::release`] gives it back; dropped unreleased (its holder
/// failed), its connection is closed rather than returned to the pool, which ends the
/// session and so the lock.
#[derive(Debug)]
pub struct KeyLock {
    conn: Option<PoolConnection<Postgres>>,
    key: String,
}

/// Waits for the lock of `key`.
pub async fn lock(pool: &PgPool, key: &str) -> Result<KeyLock, DbError> {
    let mut conn = pool.acquire().await?;
    sqlx::query("SELECT pg_advisory_lock(hashtextextended('green:' || $1, 0))")
        .bind(key)
        .execute(&mut *conn)
        .await?;
    Ok(KeyLock {
        conn: Some(conn),
        key: key.to_owned(),
    })
}

impl KeyLock {
    pub async fn release(mut self) -> Result<(), DbError> {
        if let Some(mut conn) = self.conn.take() {
            sqlx::query("SELECT pg_advisory_unlock(hashtextextended('green:' || $1, 0))")
                .bind(&self.key)
                .execute(&mut *conn)
                .await?;
        }
        Ok(())
    }
}

impl Drop for KeyLock {
    fn drop(&mut self) {
        if let Some(conn) = self.conn.take() {
            drop(conn.detach());
        }
    }
}
