//! The open-file limit the listeners' connection caps must fit in.

use crate::transport::listener::conn::ConnLimits;

/// File descriptors kept apart from the connection caps: listeners, the runtime's
/// epoll and wakers, model and tokenizer files, logs, and the socket accepted at the cap
/// only to be closed.
const RESERVED_FDS: u64 = 64;

/// Raises this process's open-file soft limit to its hard limit (`rlimit`: setrlimit,
/// capped by the OS's own per-process maximum on macOS) and returns the limit in force.
pub fn raise_open_file_limit() -> u64 {
    let before = rlimit::getrlimit(rlimit::Resource::NOFILE).map(|(soft, _)| soft);
    match rlimit::increase_nofile_limit(u64::MAX) {
        Ok(limit) => {
            tracing::info!(
                open_files = limit,
                was = before.unwrap_or(limit),
                "open-file limit"
            );
            limit
        }
        Err(e) => {
            let limit = before.unwrap_or(1024);
            tracing::warn!(error = %e, open_files = limit, "could not raise the open-file limit");
            limit
        }
    }
}

/// `limits` with the per-listener cap lowered, if need be, so that both listeners at
/// their caps stay within `open_files` (less [`RESERVED_FDS`]): at the process's file
/// limit, accept fails and every client, good or not, waits in the listen backlog.
pub fn fit_open_files(mut limits: ConnLimits, open_files: u64) -> ConnLimits {
    let room = (open_files.saturating_sub(RESERVED_FDS) / 2).max(1);
    let room = usize::try_from(room).unwrap_or(usize::MAX);
    if limits.max_connections > room {
        tracing::warn!(
            requested = limits.max_connections,
            max_connections = room,
            open_files,
            "connection cap lowered to fit the open-file limit"
        );
        limits.max_connections = room;
    }
    limits
}
