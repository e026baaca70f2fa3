//! zenoh sessions as every role opens them: peer mode, multicast and gossip
//! scouting off, only the explicit endpoints given (`tcp/127.0.0.1:PORT`).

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

/// Opens a session with [`session_config`].
///
/// # Errors
/// [`ServiceError::Transport`] when the session cannot be opened (e.g. the port is taken).
pub async fn open_session(listen: &[String], connect: &[String]) -> Result<zenoh::Session> {
    let config = session_config(listen, connect)?;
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
