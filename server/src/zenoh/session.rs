//! zenoh sessions as every role opens them: peer mode, multicast and gossip
//! scouting off, only the explicit endpoints given (`tcp/127.0.0.1:PORT`);
//! and the router (`ts2c router`) that roles on several hosts may all dial
//! instead of dialing each other, since peers do not relay. Between hosts the
//! links take TLS and zenoh's user/password ([`ZenohSecurity`]).

use super::security::ZenohSecurity;
use crate::error::{Result, ServiceError};

/// A peer-mode session config with multicast scouting off, listening on and
/// connecting to the given endpoints.
///
/// # Errors
/// [`ServiceError::Transport`] when an endpoint is malformed.
pub fn session_config(listen: &[String], connect: &[String]) -> Result<zenoh::Config> {
    let mut config = zenoh::Config::default();
    let set = |config: &mut zenoh::Config, key: &str, value: String| {
        config
            .insert_json5(key, &value)
            .map_err(|e| ServiceError::Transport(format!("zenoh config {key} = {value}: {e}")))
    };
    set(&mut config, "mode", "\"peer\"".into())?;
    set(&mut config, "scouting/multicast/enabled", "false".into())?;
    set(&mut config, "scouting/gossip/enabled", "false".into())?;
    let list = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    set(&mut config, "listen/endpoints", list(listen))?;
    set(&mut config, "connect/endpoints", list(connect))?;
    Ok(config)
}

/// [`session_config`] with the TLS and authentication of `security`.
///
/// # Errors
/// As [`session_config`]; the security's errors (a file that cannot be read).
pub fn secured_config(
    listen: &[String],
    connect: &[String],
    security: &ZenohSecurity,
) -> Result<zenoh::Config> {
    let mut config = session_config(listen, connect)?;
    security.apply(&mut config)?;
    security.warn_if_open(listen, connect);
    Ok(config)
}

/// A router-mode config with multicast scouting off, listening on `listen`:
/// it forwards every key between the sessions that connect to it.
///
/// # Errors
/// [`ServiceError::Transport`] when an endpoint is malformed; the security's errors.
pub fn router_config(listen: &[String], security: &ZenohSecurity) -> Result<zenoh::Config> {
    let mut config = secured_config(listen, &[], security)?;
    config
        .insert_json5("mode", "\"router\"")
        .map_err(|e| ServiceError::Transport(format!("zenoh config mode = router: {e}")))?;
    Ok(config)
}

/// A client-mode config dialing `routers`: the session reaches every other
/// session of the run through them (peers would expect to dial each other).
///
/// # Errors
/// [`ServiceError::Transport`] when an endpoint is malformed; the security's errors.
pub fn client_config(routers: &[String], security: &ZenohSecurity) -> Result<zenoh::Config> {
    let mut config = secured_config(&[], routers, security)?;
    // A client waits for its router (retrying 1 s, doubling to 4 s) rather than failing
    // when it starts first, as a role started beside the router often does.
    for (key, value) in [("mode", "\"client\""), ("connect/timeout_ms", "-1")] {
        config
            .insert_json5(key, value)
            .map_err(|e| ServiceError::Transport(format!("zenoh config {key} = {value}: {e}")))?;
    }
    Ok(config)
}

/// Opens a client session of [`client_config`]; waits until a router answers.
///
/// # Errors
/// [`ServiceError::Transport`] when an endpoint is malformed; the security's errors.
pub async fn open_client(routers: &[String], security: &ZenohSecurity) -> Result<zenoh::Session> {
    zenoh::open(client_config(routers, security)?)
        .await
        .map_err(|e| ServiceError::Transport(format!("opening zenoh client session: {e}")))
}

/// Opens a router with [`router_config`].
///
/// # Errors
/// [`ServiceError::Transport`] when it cannot be opened (e.g. the port is taken);
/// the security's errors.
pub async fn open_router(listen: &[String], security: &ZenohSecurity) -> Result<zenoh::Session> {
    if listen.is_empty() {
        return Err(ServiceError::InvalidArgument(
            "a router listens somewhere: give --listen tcp/HOST:PORT".into(),
        ));
    }
    zenoh::open(router_config(listen, security)?)
        .await
        .map_err(|e| ServiceError::Transport(format!("opening zenoh router: {e}")))
}

/// Opens a session with [`session_config`].
///
/// # Errors
/// [`ServiceError::Transport`] when the session cannot be opened (e.g. the port is taken).
pub async fn open_session(listen: &[String], connect: &[String]) -> Result<zenoh::Session> {
    open_peer(listen, connect, &ZenohSecurity::default()).await
}

/// Opens a peer session with [`secured_config`].
///
/// # Errors
/// [`ServiceError::Transport`] when the session cannot be opened (e.g. the port is
/// taken); the security's errors.
pub async fn open_peer(
    listen: &[String],
    connect: &[String],
    security: &ZenohSecurity,
) -> Result<zenoh::Session> {
    let config = secured_config(listen, connect, security)?;
    zenoh::open(config)
        .await
        .map_err(|e| ServiceError::Transport(format!("opening zenoh session: {e}")))
}

/// Two peer sessions on TCP loopback: the first listens on a free port, the
/// second connects to it (an arbiter and a worker in tests and benchmarks).
///
/// # Errors
/// [`ServiceError::Transport`] when no port is free or a session cannot open.
pub async fn open_loopback_pair() -> Result<(zenoh::Session, zenoh::Session)> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port()?);
    let listener = open_session(std::slice::from_ref(&endpoint), &[]).await?;
    let connector = open_session(&[], std::slice::from_ref(&endpoint)).await?;
    Ok((listener, connector))
}

/// A free TCP port on 127.0.0.1, for an explicit zenoh endpoint in tests and benchmarks.
///
/// # Errors
/// [`ServiceError::Transport`] when no port can be bound.
pub fn free_loopback_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")
        .map_err(|e| ServiceError::Transport(e.to_string()))?;
    l.local_addr()
        .map(|a| a.port())
        .map_err(|e| ServiceError::Transport(e.to_string()))
}
