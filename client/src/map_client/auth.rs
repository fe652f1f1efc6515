//! Tokens and TLS for [`MapClient`](super::MapClient): [`ConnectOptions`] and the
//! [`AttachToken`] interceptor that puts `authorization: Bearer <token>` on every call. The
//! token itself, [`BearerToken`], is `canopy_proto::auth`'s (the server checks the same type).

use std::fmt;
use std::time::Duration;

use rustls_pki_types::pem::PemObject as _;
use rustls_pki_types::CertificateDer;
use tonic::metadata::{Ascii, MetadataValue};

use super::failover::DEFAULT_RETRY_FOR;
pub use canopy_proto::auth::{BearerToken, TokenError, AUTHORIZATION};

/// How [`MapClient::connect_with`](super::MapClient::connect_with) connects. [`Default`]:
/// no token, plaintext `http://` (what [`MapClient::connect`](super::MapClient::connect)
/// does), and [`DEFAULT_RETRY_FOR`] with several servers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConnectOptions {
    /// Sent as `authorization: Bearer <token>` on every call; `None`: no header.
    pub token: Option<BearerToken>,
    /// PEM certificates (one or more) of the authorities to trust for an `https://` URL.
    /// Required for TLS: the client trusts no system roots. A URL without a scheme gets
    /// `https://` when this is set.
    pub ca_cert_pem: Option<Vec<u8>>,
    /// The name the server's certificate must carry; `None`: the URL's host.
    pub domain: Option<String>,
    /// With several servers ([`MapClient::connect_any`](super::MapClient::connect_any)):
    /// how long a call goes on trying them round, with pauses, once every server has
    /// failed over (see the `map_client` module docs); [`Duration::ZERO`]: each server once.
    /// A client of one server never retries.
    pub retry_for: Duration,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        ConnectOptions {
            token: None,
            ca_cert_pem: None,
            domain: None,
            retry_for: DEFAULT_RETRY_FOR,
        }
    }
}

/// A tonic interceptor that adds `authorization: Bearer <token>` to every request (nothing
/// without a token).
#[derive(Clone, Default)]
pub struct AttachToken {
    header: Option<MetadataValue<Ascii>>,
}

impl AttachToken {
    /// Attaches `token` (or nothing, for `None`).
    #[must_use]
    pub fn new(token: Option<&BearerToken>) -> Self {
        AttachToken {
            header: token.map(BearerToken::header_value),
        }
    }
}

impl fmt::Debug for AttachToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("AttachToken")
            .field("token", &self.header.as_ref().map(|_| "<redacted>"))
            .finish()
    }
}

impl tonic::service::Interceptor for AttachToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.header {
            request.metadata_mut().insert(AUTHORIZATION, value.clone());
        }
        Ok(request)
    }
}

/// Checks that `pem` holds at least one well-formed certificate; the reason otherwise.
pub(crate) fn check_certificates_pem(pem: &[u8]) -> Result<(), String> {
    let mut count = 0usize;
    for cert in CertificateDer::pem_slice_iter(pem) {
        cert.map_err(|e| format!("not a PEM certificate: {e}"))?;
        count += 1;
    }
    if count == 0 {
        return Err("no PEM certificate (-----BEGIN CERTIFICATE-----) found".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_and_the_interceptor_never_print_the_token() {
        let t = BearerToken::new("s3cr3t").expect("valid");
        let attach = AttachToken::new(Some(&t));
        assert!(!format!("{attach:?}").contains("s3cr3t"));
        let options = ConnectOptions {
            token: Some(t),
            ..ConnectOptions::default()
        };
        assert!(!format!("{options:?}").contains("s3cr3t"));
    }

    #[test]
    fn certificate_pem_must_hold_a_certificate() {
        assert!(check_certificates_pem(b"").is_err());
        assert!(check_certificates_pem(b"hello").is_err());
        assert!(check_certificates_pem(
            b"-----BEGIN CERTIFICATE-----\n!!!\n-----END CERTIFICATE-----\n"
        )
        .is_err());
    }
}
