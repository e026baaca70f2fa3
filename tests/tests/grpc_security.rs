//! TLS and tokens on a running embedded Pendulum run: its gRPC server presents a
//! certificate of a CA made here (rcgen), checks client certificates against
//! that CA and requires a bearer token from a file on every `ts2c.v1` call.
//! No token, a wrong token, a server the client's CA did not sign, a client
//! certificate of another CA and an expired client certificate are each refused,
//! while the run goes on to its end; health stays open without a token.

use std::path::Path;
use std::time::Duration;

use ts2c_client::ClientSecurity;
use ts2c_proto::v1 as pb;
use ts2c_proto::v1::learner_client::LearnerClient;
use ts2c_server::grpc::SecurityConfig;
use ts2c_server::run::{TrainConfig, train};
use ts2c_tests::certs::{TestCa as Ca, write};

fn run_config(dir: &Path, grpc: String, security: SecurityConfig) -> TrainConfig {
    TrainConfig {
        grpc,
        security,
        ..ts2c_tests::small_pendulum_run("secured", &dir.join("runs"))
    }
}

/// `Learner.Stats` of run `secured` through `security`: the answer's env steps, or
/// the error (connection or status) as text.
async fn stats(url: &str, security: &ClientSecurity) -> Result<u64, String> {
    let channel = ts2c_client::connect_secured(url, Duration::from_secs(5), security)
        .await
        .map_err(|e| format!("connect: {e:?}"))?;
    let req = security
        .request(pb::StatsRequest {
            run_id: "secured".into(),
        })
        .map_err(|e| e.to_string())?;
    LearnerClient::new(channel)
        .stats(req)
        .await
        .map(|r| r.into_inner().env_steps)
        .map_err(|s| format!("{:?}: {}", s.code(), s.message()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_tokens_refuse_each_bad_caller_while_the_run_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let ca = Ca::new("ts2c test CA");
    let other = Ca::new("another CA");
    let (server_cert, server_key) = ca.leaf(&["localhost", "127.0.0.1"], 4000);
    let (client_cert, client_key) = ca.leaf(&["trainer"], 4000);
    let (stranger_cert, stranger_key) = other.leaf(&["stranger"], 4000);
    let (expired_cert, expired_key) = ca.leaf(&["late"], 2021);
    let security = SecurityConfig {
        tls_cert: Some(write(dir.path(), "server.pem", &server_cert)),
        tls_key: Some(write(dir.path(), "server.key", &server_key)),
        tls_client_ca: Some(write(dir.path(), "ca.pem", &ca.pem())),
        token_file: Some(write(
            dir.path(),
            "token",
            b"correct horse battery staple\n",
        )),
        token_env: None,
    };
    let port = ts2c_server::zenoh::free_loopback_port().unwrap();
    let cfg = run_config(dir.path(), format!("127.0.0.1:{port}"), security);
    let run = tokio::spawn(async move { train(&cfg, false, std::future::pending(), |_| {}).await });
    let url = format!("https://localhost:{port}");

    let good = ClientSecurity {
        ca_pem: Some(ca.pem()),
        identity: Some((client_cert.clone(), client_key.clone())),
        domain: None,
        token: Some("correct horse battery staple".into()),
    };
    // The server is up once the good caller gets an answer.
    let mut first = Err(String::new());
    for _ in 0..100 {
        first = stats(&url, &good).await;
        if first.is_ok() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let before = first.expect("the good caller is served");

    let no_token = ClientSecurity {
        token: None,
        ..good.clone()
    };
    let e = stats(&url, &no_token).await.unwrap_err();
    assert!(
        e.starts_with("Unauthenticated") && e.contains("bearer token"),
        "{e}"
    );
    let wrong_token = ClientSecurity {
        token: Some("Tr0ub4dor&3".into()),
        ..good.clone()
    };
    let e = stats(&url, &wrong_token).await.unwrap_err();
    assert_eq!(e, "Unauthenticated: wrong bearer token");

    // A client that trusts another CA does not accept the server.
    let wrong_ca = ClientSecurity {
        ca_pem: Some(other.pem()),
        ..good.clone()
    };
    let e = stats(&url, &wrong_ca).await.unwrap_err();
    eprintln!("wrong CA: {e}");
    assert!(e.contains("connect") || e.starts_with("Unavailable"), "{e}");
    // The server refuses clients without a certificate of its CA, or with an expired one.
    for (what, identity) in [
        ("no client certificate", None),
        ("another CA's client", Some((stranger_cert, stranger_key))),
        (
            "an expired client certificate",
            Some((expired_cert, expired_key)),
        ),
    ] {
        let caller = ClientSecurity {
            identity,
            ..good.clone()
        };
        let e = stats(&url, &caller).await.unwrap_err();
        eprintln!("{what}: {e}");
        assert!(
            !e.starts_with("Unauthenticated"),
            "{what} is refused at the handshake, before any token is looked at: {e}"
        );
    }
    // Plain text to a TLS port gets nowhere.
    let plain = stats(
        &format!("http://127.0.0.1:{port}"),
        &ClientSecurity::default(),
    )
    .await;
    assert!(plain.is_err(), "{plain:?}");

    // Health needs TLS but no token.
    let channel = ts2c_client::connect_secured(&url, Duration::from_secs(5), &no_token)
        .await
        .unwrap();
    let health = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: "ts2c.v1.Learner".into(),
        })
        .await
        .expect("health answers without a token")
        .into_inner();
    assert_eq!(
        health.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    // Meanwhile the run went on, and finishes.
    let later = stats(&url, &good).await.expect("still served");
    assert!(later >= before, "{before} -> {later}");
    let report = tokio::time::timeout(Duration::from_secs(300), run)
        .await
        .expect("the run finishes")
        .expect("run task")
        .expect("run");
    assert_eq!(report.env_steps, 3000);
}

#[test]
fn a_config_naming_an_unset_token_variable_is_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = run_config(
        dir.path(),
        "127.0.0.1:0".into(),
        SecurityConfig {
            token_env: Some("TS2C_TOKEN_NOT_SET_IN_THIS_TEST".into()),
            ..SecurityConfig::default()
        },
    );
    let rt = tokio::runtime::Runtime::new().unwrap();
    let e = rt
        .block_on(train(&cfg, false, std::future::pending(), |_| {}))
        .unwrap_err();
    assert!(
        e.to_string().contains("TS2C_TOKEN_NOT_SET_IN_THIS_TEST"),
        "{e}"
    );
}
