//! API token secrets: minted at random, stored only as their SHA-256.
//!
//! A fast unkeyed hash is enough here: a secret is 256 random bits, so neither a
//! dictionary nor brute force gets from its hash back to it (slow password hashes
//! exist for low-entropy secrets). Unkeyed, so the CLI that creates the first token on
//! the database directly and the server agree without sharing a key.

use base64::Engine;
use base64::engine::general_purpose::URL_SAFE_NO_PAD;
use sha2::{Digest, Sha256};

/// Prefix of every secret: a leaked one is recognisable (e.g. by secret scanners).
pub const SECRET_PREFIX: &str = "swt_";

/// A new secret: [`SECRET_PREFIX`] and 32 random bytes in URL-safe base64 (256 bits).
pub fn mint_secret() -> String {
    let bytes: [u8; 32] = rand::random();
    format!("{SECRET_PREFIX}{}", URL_SAFE_NO_PAD.encode(bytes))
}

/// What is stored of a secret, and what a presented one is looked up by.
pub fn secret_sha256(secret: &str) -> [u8; 32] {
    Sha256::digest(secret.as_bytes()).into()
}

/// Makes a token: mints its secret, stores its hash with `role`, `label`, `created_by`
/// and the expiry. The record, and the secret (to be shown once, never stored).
pub async fn issue(
    pool: &db::PgPool,
    label: &str,
    role: db::tokens::Role,
    created_by: &str,
    expires_at: Option<chrono::DateTime<chrono::Utc>>,
) -> Result<(db::tokens::TokenRecord, String), db::DbError> {
    let secret = mint_secret();
    let t = db::tokens::create(
        pool,
        &db::tokens::NewToken {
            label,
            role,
            secret_sha256: secret_sha256(&secret),
            created_by,
            expires_at,
        },
    )
    .await?;
    Ok((t, secret))
}

/// Whether two digests are equal, in a time that does not depend on where they
/// differ (an early-exit comparison would tell an attacker how much of a guess is
/// right, byte by byte).
pub fn digests_equal(a: &[u8; 32], b: &[u8; 32]) -> bool {
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    // black_box: the optimiser may not turn the fold back into an early exit.
    std::hint::black_box(diff) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Secrets are 256 bits in the documented form, distinct, and hash as SHA-256.
    #[test]
    fn secrets_are_random_256_bit_strings_stored_as_their_sha256() {
        let a = mint_secret();
        let b = mint_secret();
        assert_ne!(a, b);
        let body = a.strip_prefix(SECRET_PREFIX).expect("prefix");
        assert_eq!(URL_SAFE_NO_PAD.decode(body).expect("base64url").len(), 32);
        // FIPS 180-2 test vector: SHA-256("abc").
        assert_eq!(
            hex::encode(secret_sha256("abc")),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    /// Equal digests compare equal; a difference in any one bit of any byte is seen.
    #[test]
    fn digests_equal_sees_every_bit() {
        let a = secret_sha256("x");
        assert!(digests_equal(&a, &a));
        for byte in 0..32 {
            for bit in 0..8 {
                let mut b = a;
                b[byte] ^= 1 << bit;
                assert!(!digests_equal(&a, &b), "byte {byte} bit {bit}");
            }
        }
    }
}
