//! zenoh adapters: every key of a run ([`keys`]), sessions that never scout
//! by multicast ([`session`]) and their TLS and users ([`security`]), put/subscribe helpers ([`pubsub`]), the
//! decide queryable and its client ([`decide`]) and the worker's outbox
//! ([`outbox`]). Payloads are the prost-encoded `ts2c.v1` messages, so gRPC
//! and zenoh share one schema.
//!
//! Adapters only: the loops that use them are in `run`, checks in `wire`.

pub mod decide;
pub mod keys;
pub mod outbox;
pub mod pubsub;
pub mod security;
pub mod session;

pub use decide::{DecideClient, serve_decide};
pub use keys::Keys;
pub use security::ZenohSecurity;
pub use session::{
    client_config, free_loopback_port, open_client, open_loopback_pair, open_peer, open_router,
    open_session, router_config, secured_config, session_config,
};
