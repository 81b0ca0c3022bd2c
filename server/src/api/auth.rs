//! The optional API key: `Authorization: Bearer <key>` on the HTTP `/v1/*`
//! routes and `authorization: Bearer <key>` metadata on the gRPC
//! `pmg.v1.MotionGenerator` service. Health, readiness, metrics, the OpenAPI
//! document and gRPC health/reflection stay open (probes and scrapers carry no
//! secret).
//!
//! Only the SHA-256 digest of the key is kept. A presented token is hashed and
//! the two digests are compared without an early exit, so the time a check
//! takes says nothing about how much of a guess was right (nor, since every
//! token becomes 32 bytes, about the key's length). The scheme name is matched
//! case-insensitively (RFC 7235); the token exactly.

use super::error::ApiError;
use crate::metrics::METRICS;
use sha2::{Digest, Sha256};

/// A configured API key (its digest; `Debug` shows nothing of it).
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey {
    digest: [u8; 32],
}

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApiKey(<redacted>)")
    }
}

fn sha256(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// Equality of two digests in time independent of where they differ.
pub fn constant_time_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    let mut diff = 0u8;
    for (x, y) in a.iter().zip(b) {
        diff |= x ^ y;
    }
    // keep the compiler from turning the fold into an early-exit comparison
    std::hint::black_box(diff) == 0
}

impl ApiKey {
    /// A key as given on the command line or in a file (surrounding whitespace,
    /// such as a file's final newline, is removed). It must be non-empty visible
    /// ASCII, since it travels in a header.
    pub fn new(key: &str) -> Result<ApiKey, String> {
        let key = key.trim();
        if key.is_empty() {
            return Err("the API key is empty".into());
        }
        if !key.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(
                "the API key must be visible ASCII characters without spaces (it is sent in a header)"
                    .into(),
            );
        }
        Ok(ApiKey {
            digest: sha256(key.as_bytes()),
        })
    }

    /// Whether `token` is the key.
    pub fn matches(&self, token: &[u8]) -> bool {
        constant_time_eq(&sha256(token), &self.digest)
    }

    /// Checks an `Authorization` header value (`None`: the header is absent).
    pub fn check(&self, authorization: Option<&[u8]>) -> Result<(), ApiError> {
        let Some(value) = authorization else {
            return Err(ApiError::Unauthorized {
                message: "this server requires an API key: send `Authorization: Bearer <key>`"
                    .into(),
            });
        };
        match bearer_token(value) {
            None => Err(ApiError::Unauthorized {
                message: "the Authorization header must be `Bearer <key>`".into(),
            }),
            Some(token) if self.matches(token) => Ok(()),
            Some(_) => Err(ApiError::Unauthorized {
                message: "the API key is not valid".into(),
            }),
        }
    }
}

/// The token of a `Bearer <token>` value.
pub fn bearer_token(value: &[u8]) -> Option<&[u8]> {
    const SCHEME: &[u8] = b"bearer";
    if value.len() <= SCHEME.len() || !value[..SCHEME.len()].eq_ignore_ascii_case(SCHEME) {
        return None;
    }
    let rest = &value[SCHEME.len()..];
    if rest[0] != b' ' {
        return None;
    }
    let token = rest.trim_ascii();
    (!token.is_empty()).then_some(token)
}

/// The key check of a request over `protocol`, counted when refused.
pub fn authorize(
    key: Option<&ApiKey>,
    authorization: Option<&[u8]>,
    protocol: &str,
) -> Result<(), ApiError> {
    let Some(key) = key else { return Ok(()) };
    key.check(authorization).inspect_err(|_| {
        METRICS.unauthorized.with_label_values(&[protocol]).inc();
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_checked_exactly() {
        let key = ApiKey::new("s3cret-Key\n").unwrap();
        assert!(key.matches(b"s3cret-Key"));
        assert!(!key.matches(b"s3cret-key"), "case matters in the token");
        assert!(!key.matches(b"s3cret-Ke"));
        assert!(!key.matches(b""));
        assert!(key.check(Some(b"Bearer s3cret-Key")).is_ok());
        assert!(
            key.check(Some(b"bearer s3cret-Key")).is_ok(),
            "scheme is case-insensitive"
        );
        for bad in [
            &b"Bearer wrong"[..],
            b"Bearer",
            b"Bearer ",
            b"Basic czNjcmV0LUtleQ==",
            b"Bearers3cret-Key",
            b"s3cret-Key",
        ] {
            let err = key.check(Some(bad)).unwrap_err();
            assert_eq!(
                err.kind(),
                "unauthorized",
                "{:?}",
                String::from_utf8_lossy(bad)
            );
        }
        assert_eq!(key.check(None).unwrap_err().kind(), "unauthorized");
        assert_eq!(format!("{key:?}"), "ApiKey(<redacted>)");
    }

    #[test]
    fn keys_must_be_usable_in_a_header() {
        assert!(ApiKey::new("").is_err());
        assert!(ApiKey::new("  \n").is_err());
        assert!(ApiKey::new("two words").is_err());
        assert!(ApiKey::new("caf\u{e9}").is_err());
    }

    #[test]
    fn constant_time_compare() {
        let a = sha256(b"a");
        let mut b = a;
        assert!(constant_time_eq(&a, &b));
        b[31] ^= 1;
        assert!(!constant_time_eq(&a, &b));
        b = a;
        b[0] ^= 0x80;
        assert!(!constant_time_eq(&a, &b));
    }

    #[test]
    fn no_key_no_check() {
        assert!(authorize(None, None, "http").is_ok());
    }
}
