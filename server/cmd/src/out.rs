//! Lines to stdout that a closed pipe does not turn into a panic.

/// Prints one line to stdout, as `println!` does, except that a stdout closed
/// by its reader (`ts2c bench --json | head -1`) is not an error. The standard
/// library ignores SIGPIPE, so `println!` panics there; letting the signal end
/// the process instead is no fix, because the in-process servers write to their
/// sockets with `writev`, which raises it for a peer gone away. The command goes
/// on and its later lines are dropped.
macro_rules! say {
    ($($arg:tt)*) => {
        $crate::out::line(format_args!($($arg)*))
    };
}
pub(crate) use say;

/// [`say`]'s body: one line, written and flushed while stdout is held.
pub(crate) fn line(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let written = out.write_fmt(args).and_then(|()| {
        out.write_all(b"\n")?;
        out.flush()
    });
    if let Err(e) = written
        && e.kind() != std::io::ErrorKind::BrokenPipe
    {
        tracing::warn!(error = %e, "could not write to stdout");
    }
}
