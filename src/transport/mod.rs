//! Network transports over the shared [`crate::engine::Engine`].

pub mod http;
