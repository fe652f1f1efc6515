//! Security at the edge: the bearer-token check ([`CheckToken`], a tonic interceptor in
//! front of every Canopy service except gRPC health) and the server's TLS identity
//! ([`TlsIdentity`]).

use std::fmt;

use canopy_proto::auth::{BearerToken, Refusal, AUTHORIZATION};
use rustls::pki_types::pem::PemObject as _;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tonic::{Request, Status};

/// Checks `authorization: Bearer <token>` on each request; lets everything through when no
/// token is configured. A missing header and a wrong token are both `Unauthenticated`, with
/// a message that says which and never contains what was sent.
#[derive(Debug, Clone)]
pub(super) struct CheckToken {
    token: Option<BearerToken>,
}

impl CheckToken {
    pub(super) fn new(token: Option<BearerToken>) -> Self {
        CheckToken { token }
    }
}

impl tonic::service::Interceptor for CheckToken {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else {
            return Ok(request);
        };
        let value = request.metadata().get(AUTHORIZATION).map(|v| v.as_bytes());
        match token.check_header(value) {
            Ok(()) => Ok(request),
            Err(Refusal::Missing) => {
                tracing::debug!("refused a call without a bearer token");
                Err(Status::unauthenticated(
                    "missing bearer token: send `authorization: Bearer <token>`",
                ))
            }
            Err(Refusal::WrongToken) => {
                tracing::debug!("refused a call with a wrong bearer token");
                Err(Status::unauthenticated("invalid bearer token"))
            }
            Err(Refusal::NotBearer) => {
                tracing::debug!("refused a call with a non-bearer authorization header");
                Err(Status::unauthenticated(
                    "invalid authorization header: expected `Bearer <token>`",
                ))
            }
        }
    }
}

/// The server's certificate chain and private key, both PEM, checked to parse. Its `Debug`
/// never shows the key.
#[derive(Clone)]
pub struct TlsIdentity {
    cert_chain_pem: Vec<u8>,
    private_key_pem: Vec<u8>,
}

/// Why a TLS identity is unusable. Messages never contain key material.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum TlsIdentityError {
    /// The certificate chain holds no PEM certificate, or a malformed one.
    #[error("certificate chain: {0}")]
    Certificate(String),
    /// The private key is not a PEM private key (PKCS#8, PKCS#1 or SEC1) of a supported
    /// kind.
    #[error("private key: {0}")]
    PrivateKey(String),
    /// The private key does not belong to the (first) certificate.
    #[error("the private key does not match the certificate: {0}")]
    Mismatch(String),
}

impl TlsIdentity {
    /// Checks that `cert_chain_pem` holds one or more certificates (the server's first),
    /// `private_key_pem` a private key rustls can sign with, and that the key is the
    /// certificate's.
    ///
    /// # Errors
    /// [`TlsIdentityError::Certificate`], [`TlsIdentityError::PrivateKey`] or
    /// [`TlsIdentityError::Mismatch`].
    pub fn from_pem(
        cert_chain_pem: Vec<u8>,
        private_key_pem: Vec<u8>,
    ) -> Result<Self, TlsIdentityError> {
        let chain = CertificateDer::pem_slice_iter(&cert_chain_pem)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| TlsIdentityError::Certificate(format!("not PEM: {e}")))?;
        if chain.is_empty() {
            return Err(TlsIdentityError::Certificate(
                "no PEM certificate (-----BEGIN CERTIFICATE-----) found".into(),
            ));
        }
        let key = PrivateKeyDer::from_pem_slice(&private_key_pem).map_err(|e| {
            TlsIdentityError::PrivateKey(format!(
                "no PEM private key (-----BEGIN PRIVATE KEY-----, RSA or EC) found: {e}"
            ))
        })?;
        // ring, the provider tonic's "tls-ring" serves with.
        let signer = rustls::crypto::ring::sign::any_supported_type(&key)
            .map_err(|e| TlsIdentityError::PrivateKey(e.to_string()))?;
        match rustls::sign::CertifiedKey::new(chain, signer).keys_match() {
            Ok(()) | Err(rustls::Error::InconsistentKeys(rustls::InconsistentKeys::Unknown)) => {}
            Err(rustls::Error::InconsistentKeys(e)) => {
                return Err(TlsIdentityError::Mismatch(format!("{e:?}")))
            }
            Err(e) => return Err(TlsIdentityError::Certificate(e.to_string())),
        }
        Ok(TlsIdentity {
            cert_chain_pem,
            private_key_pem,
        })
    }

    pub(super) fn to_tonic(&self) -> tonic::transport::Identity {
        tonic::transport::Identity::from_pem(&self.cert_chain_pem, &self.private_key_pem)
    }
}

impl fmt::Debug for TlsIdentity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TlsIdentity")
            .field("cert_chain_pem_bytes", &self.cert_chain_pem.len())
            .field("private_key_pem", &"<redacted>")
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use tonic::service::Interceptor as _;

    use super::*;

    fn call(check: &mut CheckToken, header: Option<&str>) -> Result<(), Status> {
        let mut request = Request::new(());
        if let Some(h) = header {
            request.metadata_mut().insert(
                AUTHORIZATION,
                h.parse().map_err(|_| Status::internal("bad"))?,
            );
        }
        check.call(request).map(|_| ())
    }

    #[test]
    fn tokens_are_required_compared_and_never_echoed() {
        let mut open = CheckToken::new(None);
        assert!(call(&mut open, None).is_ok());
        let mut check = CheckToken::new(Some(BearerToken::new("s3cret").expect("valid")));
        assert!(call(&mut check, Some("Bearer s3cret")).is_ok());
        assert!(call(&mut check, Some("bearer s3cret")).is_ok());
        for (header, want) in [
            (None, "missing"),
            (Some("Bearer s3creT"), "invalid bearer token"),
            (Some("Bearer s3cret2"), "invalid bearer token"),
            (Some("Bearer "), "invalid bearer token"),
            (Some("Basic s3cret"), "invalid authorization header"),
            (Some("s3cret"), "invalid authorization header"),
        ] {
            let e = call(&mut check, header).expect_err("refused");
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{header:?}");
            assert!(e.message().contains(want), "{header:?}: {}", e.message());
            assert!(
                !e.message().contains("s3cre"),
                "{header:?}: {}",
                e.message()
            );
        }
    }

    #[test]
    fn tls_identity_needs_a_certificate_and_a_key() {
        let e = TlsIdentity::from_pem(b"nothing".to_vec(), b"nothing".to_vec())
            .expect_err("no certificate");
        assert!(matches!(e, TlsIdentityError::Certificate(_)), "{e}");
        let cert = b"-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n".to_vec();
        let e =
            TlsIdentity::from_pem(cert, b"-----BEGIN NOTHING-----\n".to_vec()).expect_err("no key");
        assert!(matches!(e, TlsIdentityError::PrivateKey(_)), "{e}");
    }
}
