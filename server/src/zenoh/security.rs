//! zenoh links between hosts: TLS and user/password authentication, both
//! zenoh's own (its `tls/` links on rustls, its `usrpwd` handshake). Nothing
//! here touches a byte on the wire: it checks the files a host was given and
//! fills zenoh's `transport/link/tls` and `transport/auth/usrpwd` keys.

use std::path::{Path, PathBuf};

use crate::error::{Result, ServiceError};

/// How one process secures its zenoh links: its TLS files and its zenoh
/// user. Empty (the default) is plain TCP without authentication, right for
/// loopback and for a private network of one's own.
#[derive(Clone, Debug, Default)]
pub struct ZenohSecurity {
    /// CA certificate (PEM) the other side's certificate must chain to: a
    /// router's for a client, a client's for a router with `mtls`.
    pub tls_ca: Option<PathBuf>,
    /// This process's certificate chain (PEM): what a router (or any listener)
    /// shows, and what a client shows under `mtls`.
    pub tls_cert: Option<PathBuf>,
    /// The private key (PEM) of `tls_cert`.
    pub tls_key: Option<PathBuf>,
    /// Listeners ask for a client certificate and check it against `tls_ca`.
    pub mtls: bool,
    /// The zenoh user this process authenticates as.
    pub user: Option<String>,
    /// File holding the user's password (its first line).
    pub password_file: Option<PathBuf>,
    /// Environment variable holding the user's password.
    pub password_env: Option<String>,
    /// A listener's accepted users: `user:password` lines (zenoh's dictionary file).
    pub users_file: Option<PathBuf>,
}

impl ZenohSecurity {
    /// Whether anything is configured.
    pub fn is_empty(&self) -> bool {
        self.tls_ca.is_none()
            && self.tls_cert.is_none()
            && self.tls_key.is_none()
            && !self.mtls
            && self.user.is_none()
            && self.password_file.is_none()
            && self.password_env.is_none()
            && self.users_file.is_none()
    }

    /// Sets zenoh's TLS and authentication keys of `config` from these files,
    /// after checking that they go together and can be read.
    ///
    /// # Errors
    /// [`ServiceError::InvalidArgument`] for a half-given pair (a certificate
    /// without its key, a user without a password, mTLS without a CA) or an
    /// empty password; [`ServiceError::Io`] naming a file that cannot be read.
    pub fn apply(&self, config: &mut zenoh::Config) -> Result<()> {
        let invalid = |m: &str| {
            Err(ServiceError::InvalidArgument(format!(
                "zenoh security: {m}"
            )))
        };
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return invalid("a TLS certificate and its key go together (give both or neither)");
        }
        if self.mtls && (self.tls_ca.is_none() || self.tls_cert.is_none()) {
            return invalid(
                "mTLS checks the other side against a CA and shows a certificate: give the CA, certificate and key",
            );
        }
        let password = self.password()?;
        if self.user.is_some() != password.is_some() {
            return invalid(
                "a zenoh user and its password go together (password from a file or a variable)",
            );
        }
        let mut set = |key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| ServiceError::InvalidArgument(format!("zenoh config {key}: {e}")))
        };
        let quoted = |s: &str| serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into());
        let file = |p: &Path| -> Result<String> {
            std::fs::metadata(p).map_err(|e| ServiceError::io(p, e))?;
            Ok(quoted(&p.to_string_lossy()))
        };
        const TLS: &str = "transport/link/tls";
        if let Some(ca) = &self.tls_ca {
            set(&format!("{TLS}/root_ca_certificate"), file(ca)?)?;
        }
        if let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) {
            let (cert, key) = (file(cert)?, file(key)?);
            for side in ["listen", "connect"] {
                set(&format!("{TLS}/{side}_certificate"), cert.clone())?;
                set(&format!("{TLS}/{side}_private_key"), key.clone())?;
            }
        }
        if self.mtls {
            set(&format!("{TLS}/enable_mtls"), "true".into())?;
        }
        const USRPWD: &str = "transport/auth/usrpwd";
        if let (Some(user), Some(password)) = (&self.user, &password) {
            set(&format!("{USRPWD}/user"), quoted(user))?;
            set(&format!("{USRPWD}/password"), quoted(password))?;
        }
        if let Some(users) = &self.users_file {
            set(&format!("{USRPWD}/dictionary_file"), file(users)?)?;
        }
        Ok(())
    }

    /// The password, from its file or variable (never from a command line).
    fn password(&self) -> Result<Option<String>> {
        let password = match (&self.password_file, &self.password_env) {
            (Some(_), Some(_)) => {
                return Err(ServiceError::InvalidArgument(
                    "zenoh security: the password comes from a file or a variable, not both".into(),
                ));
            }
            (Some(path), None) => std::fs::read_to_string(path)
                .map_err(|e| ServiceError::io(path, e))?
                .lines()
                .next()
                .unwrap_or_default()
                .to_string(),
            (None, Some(var)) => std::env::var(var).map_err(|_| {
                ServiceError::InvalidArgument(format!(
                    "zenoh security: the password variable {var} is not set"
                ))
            })?,
            (None, None) => return Ok(None),
        };
        if password.is_empty() {
            return Err(ServiceError::InvalidArgument(
                "zenoh security: the password is empty".into(),
            ));
        }
        Ok(Some(password))
    }

    /// Warns about each endpoint that leaves the host without TLS or, for a
    /// listener, without users to check: anyone who reaches it could join
    /// the run (push transitions, answer as the teacher).
    pub fn warn_if_open(&self, listen: &[String], connect: &[String]) {
        for (side, endpoint) in listen
            .iter()
            .map(|e| ("listen", e))
            .chain(connect.iter().map(|e| ("connect", e)))
        {
            if endpoint_is_loopback(endpoint) {
                continue;
            }
            if !endpoint.starts_with("tls/") {
                tracing::warn!(
                    endpoint,
                    side,
                    "zenoh link off this host without TLS: the run's data crosses the network \
                     in the clear (use a tls/ endpoint with a certificate)"
                );
            }
            if side == "listen" && self.users_file.is_none() && !self.mtls {
                tracing::warn!(
                    endpoint,
                    "zenoh listener off this host checks no one: give it users \
                     (a user:password file) or mTLS"
                );
            }
        }
    }
}

/// Whether a zenoh endpoint (`proto/host:port`) stays on this host.
fn endpoint_is_loopback(endpoint: &str) -> bool {
    let address = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    let address = address.split('#').next().unwrap_or(address);
    let host = address
        .rsplit_once(':')
        .map_or(address, |(h, _)| h)
        .trim_matches(|c| c == '[' || c == ']');
    host == "localhost"
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_endpoints_are_told_from_the_others() {
        for e in ["tcp/127.0.0.1:7447", "tls/localhost:7447", "tcp/[::1]:7447"] {
            assert!(endpoint_is_loopback(e), "{e}");
        }
        for e in ["tcp/0.0.0.0:7447", "tls/10.0.0.2:7447", "tcp/router:7447"] {
            assert!(!endpoint_is_loopback(e), "{e}");
        }
    }

    #[test]
    fn half_given_pairs_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let pem = dir.path().join("cert.pem");
        std::fs::write(&pem, "x").unwrap();
        let mut config = zenoh::Config::default();
        let cases = [
            (
                ZenohSecurity {
                    tls_cert: Some(pem.clone()),
                    ..ZenohSecurity::default()
                },
                "its key",
            ),
            (
                ZenohSecurity {
                    user: Some("worker".into()),
                    ..ZenohSecurity::default()
                },
                "password",
            ),
            (
                ZenohSecurity {
                    mtls: true,
                    ..ZenohSecurity::default()
                },
                "CA",
            ),
            (
                ZenohSecurity {
                    user: Some("worker".into()),
                    password_env: Some("TS2C_TEST_UNSET_PASSWORD_VARIABLE".into()),
                    ..ZenohSecurity::default()
                },
                "not set",
            ),
            (
                ZenohSecurity {
                    tls_ca: Some(dir.path().join("missing.pem")),
                    ..ZenohSecurity::default()
                },
                "missing.pem",
            ),
        ];
        for (security, says) in cases {
            let e = security.apply(&mut config).unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        }
    }

    #[test]
    fn the_files_land_in_zenohs_own_keys() {
        let dir = tempfile::tempdir().unwrap();
        let file = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let security = ZenohSecurity {
            tls_ca: Some(file("ca.pem", "ca")),
            tls_cert: Some(file("cert.pem", "cert")),
            tls_key: Some(file("key.pem", "key")),
            mtls: true,
            user: Some("worker".into()),
            password_file: Some(file("password", "s3cret\n")),
            users_file: Some(file("users", "worker:s3cret\n")),
            ..ZenohSecurity::default()
        };
        let mut config = zenoh::Config::default();
        security.apply(&mut config).unwrap();
        let get = |key: &str| config.get_json(key).unwrap();
        assert!(get("transport/link/tls/root_ca_certificate").contains("ca.pem"));
        assert!(get("transport/link/tls/connect_certificate").contains("cert.pem"));
        assert!(get("transport/link/tls/listen_private_key").contains("key.pem"));
        assert_eq!(get("transport/link/tls/enable_mtls"), "true");
        assert_eq!(get("transport/auth/usrpwd/user"), "\"worker\"");
        assert_eq!(get("transport/auth/usrpwd/password"), "\"s3cret\"");
        assert!(get("transport/auth/usrpwd/dictionary_file").contains("users"));
    }
}
