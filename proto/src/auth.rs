//! Bearer tokens, which both ends of the API share: what a client sends as
//! `authorization: Bearer <token>` and a server checks it against.

use std::fmt;
use std::path::{Path, PathBuf};

use subtle::ConstantTimeEq as _;
use tonic::metadata::{Ascii, MetadataValue};

/// The metadata key a bearer token travels in (lower case, as HTTP/2 requires).
pub const AUTHORIZATION: &str = "authorization";

/// A shared secret sent as `authorization: Bearer <token>`. Non-empty and visible ASCII
/// (`!` to `~`, no spaces), so it is always a valid header value. Its `Debug` never shows
/// it, and [`BearerToken::matches`] compares in constant time.
#[derive(Clone)]
pub struct BearerToken(String);

/// Why a token (or a token file) is unusable. Messages never contain the token.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    /// The token is empty (a token file that holds only whitespace, too).
    #[error("the token is empty")]
    Empty,
    /// The token has a character outside visible ASCII (`!` to `~`).
    #[error("the token has a character that is not visible ASCII ('!' to '~') at byte {index}")]
    InvalidCharacter {
        /// Byte offset of the first bad character.
        index: usize,
    },
    /// The token file could not be read.
    #[error("cannot read token file {}: {error}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error (in the message, so not also a `source`).
        error: std::io::Error,
    },
    /// The token file's content is not a usable token.
    #[error("token file {}: {reason}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong with its content.
        reason: Box<TokenError>,
    },
}

impl BearerToken {
    /// Checks `token` (non-empty, visible ASCII) and wraps it.
    ///
    /// # Errors
    /// [`TokenError::Empty`] or [`TokenError::InvalidCharacter`].
    pub fn new(token: impl Into<String>) -> Result<Self, TokenError> {
        let token = token.into();
        if token.is_empty() {
            return Err(TokenError::Empty);
        }
        if let Some(index) = token.bytes().position(|b| !b.is_ascii_graphic()) {
            return Err(TokenError::InvalidCharacter { index });
        }
        Ok(BearerToken(token))
    }

    /// Reads a token from a file, dropping trailing whitespace (the newline an editor or
    /// `echo` leaves).
    ///
    /// # Errors
    /// [`TokenError::Read`] if the file cannot be read (or is not UTF-8);
    /// [`TokenError::File`] naming the file if its content is empty or not a valid token.
    pub fn from_file(path: &Path) -> Result<Self, TokenError> {
        let text = std::fs::read_to_string(path).map_err(|error| TokenError::Read {
            path: path.to_owned(),
            error,
        })?;
        BearerToken::new(text.trim_end()).map_err(|reason| TokenError::File {
            path: path.to_owned(),
            reason: Box::new(reason),
        })
    }

    /// The token itself (to send it by other means; keep it out of logs).
    #[must_use]
    pub fn expose(&self) -> &str {
        &self.0
    }

    /// Whether `presented` is this token, in time that depends only on the lengths
    /// ([`subtle::ConstantTimeEq`]: no early exit at the first difference).
    #[must_use]
    pub fn matches(&self, presented: &[u8]) -> bool {
        self.0.as_bytes().ct_eq(presented).into()
    }

    /// Checks the value of a request's `authorization` header (`None`: the request had
    /// none) against this token: `Bearer <token>`, the scheme in any case (RFC 7235) and one
    /// space before the token, which is compared in constant time. The one parser of the
    /// header, for the gRPC interceptor and the viewer's HTTP API.
    ///
    /// # Errors
    /// The [`Refusal`]: no header, not a bearer header, or another token.
    pub fn check_header(&self, value: Option<&[u8]>) -> Result<(), Refusal> {
        let value = value.ok_or(Refusal::Missing)?;
        let presented = value
            .split_at_checked(7)
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case(b"bearer "))
            .map(|(_, token)| token)
            .ok_or(Refusal::NotBearer)?;
        if self.matches(presented) {
            Ok(())
        } else {
            Err(Refusal::WrongToken)
        }
    }

    /// `Bearer <token>` as a metadata value marked sensitive (never printed by tonic).
    #[must_use]
    pub fn header_value(&self) -> MetadataValue<Ascii> {
        // Visible ASCII is always a valid header value: `new` checked it.
        let mut value = MetadataValue::try_from(format!("Bearer {}", self.0))
            .unwrap_or_else(|_| MetadataValue::from_static("Bearer"));
        value.set_sensitive(true);
        value
    }
}

// Equality in constant time too (options structs holding a token compare with `==`).
impl PartialEq for BearerToken {
    fn eq(&self, other: &Self) -> bool {
        self.matches(other.0.as_bytes())
    }
}

impl Eq for BearerToken {}

impl fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("BearerToken(<redacted>)")
    }
}

/// Why [`BearerToken::check_header`] refused a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// No `authorization` header.
    Missing,
    /// An `authorization` header of another scheme than `Bearer`.
    NotBearer,
    /// A bearer token other than the server's.
    WrongToken,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_checked_compared_and_never_printed() {
        assert!(matches!(BearerToken::new(""), Err(TokenError::Empty)));
        assert!(matches!(
            BearerToken::new("ab c"),
            Err(TokenError::InvalidCharacter { index: 2 })
        ));
        assert!(matches!(
            BearerToken::new("é"),
            Err(TokenError::InvalidCharacter { index: 0 })
        ));
        let t = BearerToken::new("s3cr3t").expect("valid");
        assert!(t.matches(b"s3cr3t"));
        assert!(!t.matches(b"s3cr3T"));
        assert!(!t.matches(b"s3cr3"));
        assert!(!t.matches(b""));
        assert!(!format!("{t:?}").contains("s3cr3t"));
    }

    #[test]
    fn token_files_are_trimmed_and_empty_ones_refused() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("token");
        std::fs::write(&path, "abc\r\n \n").expect("write");
        assert_eq!(
            BearerToken::from_file(&path).expect("valid").expose(),
            "abc"
        );
        std::fs::write(&path, " \n").expect("write");
        let e = BearerToken::from_file(&path).expect_err("empty");
        assert!(
            e.to_string().contains("token") && e.to_string().contains("empty"),
            "{e}"
        );
        assert!(e.to_string().contains(&path.display().to_string()), "{e}");
        let missing = dir.path().join("missing");
        let e = BearerToken::from_file(&missing).expect_err("missing");
        assert!(matches!(e, TokenError::Read { .. }));
        assert!(
            e.to_string().contains(&missing.display().to_string()),
            "{e}"
        );
    }

    #[test]
    fn headers_are_parsed_once_for_every_caller() {
        let t = BearerToken::new("s3cret").expect("valid");
        assert_eq!(t.check_header(Some(b"Bearer s3cret")), Ok(()));
        assert_eq!(t.check_header(Some(b"bEARER s3cret")), Ok(()));
        assert_eq!(t.check_header(None), Err(Refusal::Missing));
        assert_eq!(
            t.check_header(Some(b"Basic s3cret")),
            Err(Refusal::NotBearer)
        );
        assert_eq!(t.check_header(Some(b"Bearer")), Err(Refusal::NotBearer));
        assert_eq!(
            t.check_header(Some(b"Bearer s3cre")),
            Err(Refusal::WrongToken)
        );
        assert_eq!(
            t.check_header(Some(b"Bearer  s3cret")),
            Err(Refusal::WrongToken)
        );
    }
}
