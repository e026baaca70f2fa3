//! Every protobuf <-> domain conversion and every check of outside input, in
//! one place: decide queries and answers ([`decide`]), transitions
//! ([`transitions`]), remote env sessions ([`env`]), the metrics payloads and their names ([`metrics`]),
//! policies and stats ([`status`]).
//!
//! What crosses here from outside is checked before it takes a queue slot:
//! a refusal is an INVALID_ARGUMENT, RESOURCE_EXHAUSTED or NOT_FOUND error,
//! counted at the handle it was meant for. Nothing here does I/O.

pub mod decide;
pub mod env;
pub mod metrics;
pub mod status;
pub mod transitions;

use crate::error::{Result, ServiceError};

/// Largest encoded request the services accept (4 MiB); larger ones get RESOURCE_EXHAUSTED.
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;

/// RESOURCE_EXHAUSTED for a message of `len` encoded bytes over [`MAX_MESSAGE_BYTES`].
///
/// # Errors
/// [`ServiceError::ResourceExhausted`] naming both sizes.
pub fn check_size(len: usize) -> Result<()> {
    if len > MAX_MESSAGE_BYTES {
        return Err(ServiceError::ResourceExhausted(format!(
            "request of {len} bytes exceeds the limit of {MAX_MESSAGE_BYTES}"
        )));
    }
    Ok(())
}

/// Decodes a protobuf message from outside.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] when `bytes` are not a `what`.
pub fn decode<M: prost::Message + Default>(bytes: &[u8], what: &str) -> Result<M> {
    M::decode(bytes).map_err(|e| ServiceError::InvalidArgument(format!("not a {what}: {e}")))
}

/// NOT_FOUND unless a request's run id is the one this `service` serves.
///
/// # Errors
/// [`ServiceError::NotFound`] naming both ids.
pub fn check_run(requested: &str, served: &str, service: &str) -> Result<()> {
    if requested == served {
        return Ok(());
    }
    Err(ServiceError::NotFound(format!(
        "run {requested:?} (this {service} serves run {served:?})"
    )))
}

/// A worker id names a zenoh key (`ts2c/<run>/acks/<worker>`): 1 to 128 letters,
/// digits, `-`, `_`, `.`.
///
/// # Errors
/// [`ServiceError::InvalidArgument`] naming the first bad character.
pub fn check_worker_id(id: &str) -> Result<()> {
    if id.is_empty() {
        return Err(ServiceError::InvalidArgument("worker_id is empty".into()));
    }
    if id.len() > 128 {
        return Err(ServiceError::InvalidArgument(format!(
            "worker_id of {} bytes exceeds 128",
            id.len()
        )));
    }
    match id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        Some(c) => Err(ServiceError::InvalidArgument(format!(
            "worker_id {id:?} has {c:?}; use letters, digits, '-', '_' and '.'"
        ))),
        None => Ok(()),
    }
}

/// Checks that a `kind` (batch, push) of `n` `unit`s is neither empty nor over `max`.
fn check_count(n: usize, max: usize, kind: &str, unit: &str) -> Result<()> {
    if n == 0 {
        return Err(ServiceError::InvalidArgument(format!("empty {kind}")));
    }
    if n > max {
        return Err(ServiceError::ResourceExhausted(format!(
            "{kind} of {n} {unit} exceeds the limit of {max}"
        )));
    }
    Ok(())
}

/// Checks `v` of item `index` has `want` finite values.
fn check_floats(what: &str, index: usize, v: &[f32], want: usize) -> Result<()> {
    if v.len() != want {
        return Err(ServiceError::InvalidArgument(format!(
            "item {index}: {what} has {} values, expected {want}",
            v.len()
        )));
    }
    if let Some(j) = v.iter().position(|x| !x.is_finite()) {
        return Err(ServiceError::InvalidArgument(format!(
            "item {index}: {what}[{j}] is {} (must be finite)",
            v[j]
        )));
    }
    Ok(())
}

/// Checks that every action of item `index` is in [-1, 1].
fn check_unit(what: &str, index: usize, v: &[f32]) -> Result<()> {
    if v.iter().any(|a| a.abs() > 1.0) {
        return Err(ServiceError::InvalidArgument(format!(
            "item {index}: {what} outside [-1, 1]"
        )));
    }
    Ok(())
}
