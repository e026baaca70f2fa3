//! Who may call the gRPC services: TLS (rustls) with the certificate and key
//! of the config and, optionally, a client-certificate check against a CA;
//! and a bearer token that every call of a `ts2c.v1` service must carry
//! (`authorization: Bearer <token>`), compared in constant time. Health and
//! reflection stay open, so probes and tools work without credentials.
//!
//! The token comes from a file or an environment variable, never from the
//! command line or the config itself, and is never logged.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};

use crate::error::{Result, ServiceError};

/// Where a server's TLS material and token come from (`[security]` in a run config).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SecurityConfig {
    /// PEM certificate chain the gRPC server presents; with `tls_key`, turns TLS on.
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `tls_cert`.
    pub tls_key: Option<PathBuf>,
    /// PEM CA bundle: when set, clients must present a certificate it signed.
    pub tls_client_ca: Option<PathBuf>,
    /// File whose content (trimmed) is the bearer token every `ts2c.v1` call must carry.
    pub token_file: Option<PathBuf>,
    /// Environment variable holding the token instead (e.g. `TS2C_TOKEN`).
    pub token_env: Option<String>,
}

impl SecurityConfig {
    /// The bearer token (trimmed) and where it came from, when one is
    /// configured: what servers require and what this run's own clients send.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for both a file and a variable, an
    /// unset variable or a file that is not UTF-8; [`ServiceError::Io`] for a
    /// file that cannot be read.
    pub fn token(&self) -> Result<Option<(String, String)>> {
        match (&self.token_file, &self.token_env) {
            (None, None) => Ok(None),
            (Some(file), None) => {
                let bytes = std::fs::read(file).map_err(|e| ServiceError::io(file, e))?;
                let text = String::from_utf8(bytes).map_err(|_| {
                    ServiceError::InvalidArgument(format!("{}: not UTF-8", file.display()))
                })?;
                Ok(Some((text.trim().to_string(), file.display().to_string())))
            }
            (None, Some(var)) => {
                let text = std::env::var(var).map_err(|_| {
                    ServiceError::InvalidArgument(format!(
                        "security.token_env names {var}, which is not set"
                    ))
                })?;
                Ok(Some((text.trim().to_string(), var.clone())))
            }
            (Some(_), Some(_)) => Err(ServiceError::InvalidArgument(
                "security.token_file and security.token_env: give one".into(),
            )),
        }
    }
}

/// The security of one gRPC server, loaded: TLS settings and the token.
#[derive(Clone, Default)]
pub struct GrpcSecurity {
    tls: Option<ServerTlsConfig>,
    token: Option<BearerToken>,
}

impl std::fmt::Debug for GrpcSecurity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrpcSecurity")
            .field("tls", &self.tls.is_some())
            .field("token", &self.token.is_some())
            .finish()
    }
}

impl GrpcSecurity {
    /// Reads the files and the variable `config` names.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a certificate without a key (or the
    /// reverse), both a token file and a token variable, an empty token or an
    /// unset variable; [`ServiceError::Io`] for a file that cannot be read.
    pub fn load(config: &SecurityConfig) -> Result<Self> {
        let read = |p: &Path| std::fs::read(p).map_err(|e| ServiceError::io(p, e));
        let tls = match (&config.tls_cert, &config.tls_key) {
            (None, None) => {
                if config.tls_client_ca.is_some() {
                    return Err(ServiceError::InvalidArgument(
                        "security.tls_client_ca needs security.tls_cert and security.tls_key"
                            .into(),
                    ));
                }
                None
            }
            (Some(cert), Some(key)) => {
                let mut tls =
                    ServerTlsConfig::new().identity(Identity::from_pem(read(cert)?, read(key)?));
                if let Some(ca) = &config.tls_client_ca {
                    tls = tls.client_ca_root(Certificate::from_pem(read(ca)?));
                }
                Some(tls)
            }
            _ => {
                return Err(ServiceError::InvalidArgument(
                    "security.tls_cert and security.tls_key go together".into(),
                ));
            }
        };
        let token = match config.token()? {
            Some((text, source)) => Some(BearerToken::new(&text, &source)?),
            None => None,
        };
        Ok(Self { tls, token })
    }

    /// Security with a token given directly (tests, embedding programs).
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for an empty token.
    pub fn with_token(mut self, token: &str) -> Result<Self> {
        self.token = Some(BearerToken::new(token, "the token given")?);
        Ok(self)
    }

    /// Whether TLS is on.
    pub fn tls(&self) -> Option<&ServerTlsConfig> {
        self.tls.as_ref()
    }

    /// The check every `ts2c.v1` call passes through.
    pub fn interceptor(&self) -> TokenCheck {
        TokenCheck {
            token: self.token.clone(),
        }
    }

    /// Warns when `addr` is reachable from other hosts without TLS or a token.
    pub fn warn_if_open(&self, addr: std::net::SocketAddr) {
        if !addr.ip().is_loopback() && (self.tls.is_none() || self.token.is_none()) {
            tracing::warn!(
                %addr,
                tls = self.tls.is_some(),
                token = self.token.is_some(),
                "gRPC listens beyond loopback without TLS and a token: anyone who reaches \
                 the port can push transitions or teach (set [security] in the config)"
            );
        }
    }
}

/// A bearer token, kept as the bytes of the whole header value it must match.
#[derive(Clone)]
struct BearerToken(Arc<[u8]>);

impl BearerToken {
    fn new(token: &str, source: &str) -> Result<Self> {
        if token.is_empty() {
            return Err(ServiceError::InvalidArgument(format!(
                "the token from {source} is empty"
            )));
        }
        Ok(Self(format!("Bearer {token}").into_bytes().into()))
    }
}

/// Refuses `ts2c.v1` calls without the configured token (UNAUTHENTICATED);
/// passes everything when no token is configured.
#[derive(Clone)]
pub struct TokenCheck {
    token: Option<BearerToken>,
}

impl TokenCheck {
    /// Whether a token is required at all.
    pub fn required(&self) -> bool {
        self.token.is_some()
    }

    /// Checks an `authorization` header value (`Bearer <token>`), in constant
    /// time: `Err` says why it is refused (the same words on every transport).
    ///
    /// # Errors
    /// The refusal's message: no header, or a wrong token.
    pub fn check(&self, authorization: Option<&[u8]>) -> Result<(), &'static str> {
        let Some(want) = &self.token else {
            return Ok(());
        };
        let Some(got) = authorization else {
            return Err("this server requires a bearer token (authorization: Bearer <token>)");
        };
        if bool::from(got.ct_eq(&want.0)) {
            Ok(())
        } else {
            Err("wrong bearer token")
        }
    }
}

impl Interceptor for TokenCheck {
    fn call(&mut self, req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        let header = req.metadata().get("authorization").map(|v| v.as_bytes());
        match self.check(header) {
            Ok(()) => Ok(req),
            Err(why) => Err(tonic::Status::unauthenticated(why)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn call(check: &mut TokenCheck, header: Option<&str>) -> Result<(), tonic::Code> {
        let mut req = tonic::Request::new(());
        if let Some(h) = header {
            req.metadata_mut()
                .insert("authorization", h.parse().unwrap());
        }
        check.call(req).map(|_| ()).map_err(|s| s.code())
    }

    #[test]
    fn the_token_is_checked_whole() {
        let sec = GrpcSecurity::default().with_token("s3cret").unwrap();
        let mut check = sec.interceptor();
        assert_eq!(call(&mut check, Some("Bearer s3cret")), Ok(()));
        for bad in [
            None,
            Some("Bearer s3cre"),
            Some("Bearer s3cret2"),
            Some("s3cret"),
        ] {
            assert_eq!(
                call(&mut check, bad),
                Err(tonic::Code::Unauthenticated),
                "{bad:?}"
            );
        }
        let mut open = GrpcSecurity::default().interceptor();
        assert_eq!(call(&mut open, None), Ok(()));
    }

    #[test]
    fn configs_that_cannot_work_are_refused_naming_the_fields() {
        let refused = |c: SecurityConfig| GrpcSecurity::load(&c).unwrap_err().to_string();
        let e = refused(SecurityConfig {
            tls_cert: Some("c.pem".into()),
            ..SecurityConfig::default()
        });
        assert!(e.contains("tls_key"), "{e}");
        let e = refused(SecurityConfig {
            token_env: Some("TS2C_TEST_TOKEN_THAT_IS_NOT_SET".into()),
            ..SecurityConfig::default()
        });
        assert!(e.contains("not set"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("token");
        std::fs::write(&empty, "\n").unwrap();
        let e = refused(SecurityConfig {
            token_file: Some(empty),
            ..SecurityConfig::default()
        });
        assert!(e.contains("empty"), "{e}");
    }
}
