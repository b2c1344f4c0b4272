//! Bearer-token authentication (`--token` / `SDVT_TOKEN`): when a token is configured, every
//! request except the health endpoints must carry `authorization: Bearer <token>`.

use crate::errors::ApiError;
use sha2::{Digest, Sha256};

#[derive(Clone, Debug)]
pub struct Auth {
    /// sha256 of the expected token (compared in constant time), if one is required.
    expected: Option<[u8; 32]>,
}

impl Auth {
    pub fn new(token: Option<&str>) -> Self {
        Self { expected: token.map(|t| Sha256::digest(t.as_bytes()).into()) }
    }

    pub fn required(&self) -> bool {
        self.expected.is_some()
    }

    /// Check the value of an `authorization` header (None when absent).
    pub fn check(&self, header: Option<&[u8]>) -> Result<(), ApiError> {
        let Some(expected) = &self.expected else { return Ok(()) };
        match header {
            None => Err(ApiError::unauthenticated("this server requires `authorization: Bearer <token>`")),
            Some(value) => {
                let token = value.strip_prefix(b"Bearer ").or_else(|| value.strip_prefix(b"bearer "));
                let given: [u8; 32] = Sha256::digest(token.unwrap_or(b"")).into();
                let same = given.iter().zip(expected).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0;
                if token.is_some() && same {
                    Ok(())
                } else {
                    Err(ApiError::unauthenticated("the bearer token is wrong"))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_checked_only_when_configured() {
        assert!(Auth::new(None).check(None).is_ok());
        let auth = Auth::new(Some("s3cret"));
        assert!(auth.check(Some(b"Bearer s3cret")).is_ok());
        for bad in [None, Some(&b"Bearer wrong"[..]), Some(b"s3cret"), Some(b"Basic s3cret"), Some(b"Bearer ")] {
            assert_eq!(auth.check(bad).unwrap_err().code, crate::errors::Code::Unauthenticated);
        }
    }
}
