//! What a zenoh router with TLS, mTLS and users refuses: a client with a
//! wrong password or none, a client that trusts another CA, plain TCP to its
//! TLS port, a client without a certificate under mTLS, and a router whose
//! certificate expired. A client let in gets a put from another one through
//! the router. All on 127.0.0.1 (certificates made here, rcgen).

use std::path::{Path, PathBuf};
use std::time::Duration;

use ts2c_server::zenoh::{ZenohSecurity, client_config, open_router};
use ts2c_tests::certs::{TestCa, write};

/// The files of one test: a CA, the router's certificate, a client's, the users.
struct Files {
    ca: PathBuf,
    other_ca: PathBuf,
    router: (PathBuf, PathBuf),
    expired_router: (PathBuf, PathBuf),
    client: (PathBuf, PathBuf),
    users: PathBuf,
    password: PathBuf,
    wrong_password: PathBuf,
}

fn files(dir: &Path) -> Files {
    let ca = TestCa::new("ts2c zenoh CA");
    let other = TestCa::new("another CA");
    let pair = |name: &str, (cert, key): (Vec<u8>, Vec<u8>)| {
        (
            write(dir, &format!("{name}.pem"), &cert),
            write(dir, &format!("{name}.key"), &key),
        )
    };
    Files {
        ca: write(dir, "ca.pem", &ca.pem()),
        other_ca: write(dir, "other-ca.pem", &other.pem()),
        router: pair("router", ca.leaf(&["127.0.0.1", "localhost"], 2100)),
        expired_router: pair("expired", ca.leaf(&["127.0.0.1", "localhost"], 2021)),
        client: pair("client", ca.leaf(&["ts2c-worker"], 2100)),
        users: write(dir, "users", b"worker:s3cret\n"),
        password: write(dir, "password", b"s3cret\n"),
        wrong_password: write(dir, "wrong", b"guess\n"),
    }
}

fn endpoint() -> String {
    format!(
        "tls/127.0.0.1:{}",
        ts2c_server::zenoh::free_loopback_port().unwrap()
    )
}

/// The router's security: its certificate, the CA for clients' under `mtls`, the users.
fn router_security(f: &Files, cert: &(PathBuf, PathBuf), mtls: bool) -> ZenohSecurity {
    ZenohSecurity {
        tls_ca: Some(f.ca.clone()),
        tls_cert: Some(cert.0.clone()),
        tls_key: Some(cert.1.clone()),
        mtls,
        users_file: Some(f.users.clone()),
        ..ZenohSecurity::default()
    }
}

/// A client that trusts the CA and logs in as `worker` with `password`.
fn client_security(f: &Files, password: &Path) -> ZenohSecurity {
    ZenohSecurity {
        tls_ca: Some(f.ca.clone()),
        user: Some("worker".into()),
        password_file: Some(password.to_path_buf()),
        ..ZenohSecurity::default()
    }
}

/// Opens a client of `security` on `endpoint`, giving up after 3 s (roles
/// wait for their router without end; a test must not).
async fn open(endpoint: &str, security: &ZenohSecurity) -> Result<zenoh::Session, String> {
    let mut config = client_config(&[endpoint.to_string()], security).map_err(|e| e.to_string())?;
    for (key, value) in [
        ("connect/timeout_ms", "3000"),
        ("connect/exit_on_failure", "true"),
    ] {
        config.insert_json5(key, value).unwrap();
    }
    zenoh::open(config).await.map_err(|e| e.to_string())
}

/// A put from one client reaches another through the router.
async fn put_reaches(a: &zenoh::Session, b: &zenoh::Session) -> bool {
    let sub = a.declare_subscriber("ts2c/secured/probe").await.unwrap();
    for _ in 0..50 {
        b.put("ts2c/secured/probe", "hello").await.unwrap();
        if let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_millis(100), sub.recv_async()).await
        {
            return sample.payload().to_bytes().as_ref() == b"hello";
        }
    }
    false
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tls_router_with_users_lets_in_only_who_it_should() {
    let dir = tempfile::tempdir().unwrap();
    let f = files(dir.path());
    let at = endpoint();
    let router = open_router(
        std::slice::from_ref(&at),
        &router_security(&f, &f.router, false),
    )
    .await
    .unwrap();
    let good = client_security(&f, &f.password);
    let a = open(&at, &good)
        .await
        .expect("the right user and CA get in");
    let b = open(&at, &good).await.expect("a second client too");
    assert!(put_reaches(&a, &b).await, "a put crosses the TLS router");

    let refused = [
        (
            "a wrong password",
            client_security(&f, &f.wrong_password),
            at.clone(),
        ),
        (
            "no user",
            ZenohSecurity {
                tls_ca: Some(f.ca.clone()),
                ..ZenohSecurity::default()
            },
            at.clone(),
        ),
        (
            "another CA",
            ZenohSecurity {
                tls_ca: Some(f.other_ca.clone()),
                ..client_security(&f, &f.password)
            },
            at.clone(),
        ),
        (
            "plain TCP to the TLS port",
            client_security(&f, &f.password),
            at.replace("tls/", "tcp/"),
        ),
    ];
    for (what, security, endpoint) in refused {
        let e = open(&endpoint, &security).await.err();
        assert!(e.is_some(), "{what}: let in");
        eprintln!(
            "{what}: refused ({})",
            e.unwrap_or_default().lines().next().unwrap_or_default()
        );
    }
    // Those refused did not disturb the clients already in.
    assert!(put_reaches(&b, &a).await);
    for s in [a, b, router] {
        s.close().await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn under_mtls_a_client_needs_a_certificate_and_an_expired_router_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let f = files(dir.path());
    let at = endpoint();
    let router = open_router(
        std::slice::from_ref(&at),
        &router_security(&f, &f.router, true),
    )
    .await
    .unwrap();
    let with_cert = ZenohSecurity {
        tls_cert: Some(f.client.0.clone()),
        tls_key: Some(f.client.1.clone()),
        mtls: true,
        ..client_security(&f, &f.password)
    };
    let a = open(&at, &with_cert)
        .await
        .expect("a client certificate of the CA gets in");
    let without = ZenohSecurity {
        mtls: true,
        ..client_security(&f, &f.password)
    };
    // mTLS without a certificate of one's own is refused before dialing.
    let e = open(&at, &without)
        .await
        .expect_err("no client certificate");
    assert!(e.contains("CA, certificate and key"), "{e}");
    let plain = client_security(&f, &f.password);
    assert!(
        open(&at, &plain).await.is_err(),
        "a client without a certificate is let in"
    );
    a.close().await.unwrap();
    router.close().await.unwrap();

    let at = endpoint();
    let expired = open_router(
        std::slice::from_ref(&at),
        &router_security(&f, &f.expired_router, false),
    )
    .await
    .unwrap();
    let e = open(&at, &client_security(&f, &f.password)).await.err();
    assert!(
        e.is_some(),
        "a router whose certificate expired in 2021 is trusted"
    );
    expired.close().await.unwrap();
}
