//! The protobuf codec of the generated gRPC code: prost's, except that a message that
//! does not parse is INVALID_ARGUMENT (bad client input) rather than tonic's INTERNAL;
//! and the check of a request body's length-prefixed framing, for the same reason.

use axum::body::Bytes;
use hyper::body::{Body, Frame, SizeHint};
use std::marker::PhantomData;
use std::pin::Pin;
use std::task::{Context, Poll};
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic::Status;
use tonic_prost::{ProstCodec, ProstDecoder};

pub struct InvalidArgumentCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for InvalidArgumentCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> Codec for InvalidArgumentCodec<T, U>
where
    T: prost::Message + Send + 'static,
    U: prost::Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = <ProstCodec<T, U> as Codec>::Encoder;
    type Decoder = InvalidArgumentDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::default().encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        InvalidArgumentDecoder(ProstDecoder::default())
    }
}

pub struct InvalidArgumentDecoder<U>(ProstDecoder<U>);

impl<U: prost::Message + Default> Decoder for InvalidArgumentDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        self.0.decode(buf).map_err(|s| {
            Status::invalid_argument(format!("invalid body: malformed protobuf: {}", s.message()))
        })
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.0.buffer_settings()
    }
}

/// The gRPC length-prefixed framing of a request body (a flag byte, a 4-byte big-endian
/// length, the message), scanned as the body's chunks arrive: where a message begins and
/// ends, and whether the framing is well formed. Payload bytes are only counted.
#[derive(Debug, Default, Clone)]
pub(crate) struct FrameScanner {
    /// Bytes of the current message's 5-byte prefix seen so far.
    prefix: [u8; 5],
    prefix_len: usize,
    /// Payload bytes of the current message still to come, once its prefix is complete.
    payload_left: usize,
    /// Bytes of the current, unfinished message received so far (prefix included).
    partial: usize,
}

/// What one chunk did to the framing.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Scanned {
    /// Messages completed by this chunk.
    pub completed: usize,
}

impl FrameScanner {
    /// Scans the next chunk of the body. A prefix whose flag is neither 0 (plain) nor 1
    /// (compressed) is INVALID_ARGUMENT; a compressed message is INTERNAL, as the gRPC
    /// compression spec requires when the call declares no `grpc-encoding` (this server
    /// accepts none, so a call that declares one is refused before its body is read).
    pub fn feed(&mut self, mut chunk: &[u8]) -> Result<Scanned, Status> {
        let mut scanned = Scanned::default();
        while !chunk.is_empty() {
            if self.prefix_len < 5 {
                let take = (5 - self.prefix_len).min(chunk.len());
                self.prefix[self.prefix_len..self.prefix_len + take]
                    .copy_from_slice(&chunk[..take]);
                self.prefix_len += take;
                self.partial += take;
                chunk = &chunk[take..];
                if self.prefix_len < 5 {
                    break;
                }
                match self.prefix[0] {
                    0 => {}
                    1 => {
                        return Err(Status::internal(
                            "invalid gRPC framing: a message has the compressed flag set but \
                             the call declares no grpc-encoding",
                        ))
                    }
                    f => {
                        return Err(Status::invalid_argument(format!(
                            "invalid gRPC framing: compressed flag {f} (only 0 and 1 exist)"
                        )))
                    }
                }
                let len = u32::from_be_bytes(self.prefix[1..5].try_into().unwrap());
                self.payload_left = len as usize;
            }
            let take = self.payload_left.min(chunk.len());
            self.payload_left -= take;
            self.partial += take;
            chunk = &chunk[take..];
            if self.payload_left == 0 {
                // The message is complete (an empty one right after its prefix).
                scanned.completed += 1;
                self.prefix_len = 0;
                self.partial = 0;
            }
        }
        Ok(scanned)
    }

    /// Whether a message has begun and not yet ended.
    pub fn mid_message(&self) -> bool {
        self.partial > 0
    }

    /// Bytes of the unfinished message received so far.
    pub fn partial_bytes(&self) -> usize {
        self.partial
    }

    /// At the end of the body: INVALID_ARGUMENT if it ended inside a message.
    pub fn finish(&self) -> Result<(), Status> {
        if self.prefix_len > 0 && self.prefix_len < 5 {
            return Err(Status::invalid_argument(format!(
                "invalid gRPC framing: the body ended {} bytes into a 5-byte message prefix",
                self.prefix_len
            )));
        }
        if self.payload_left > 0 {
            let len = u32::from_be_bytes(self.prefix[1..5].try_into().unwrap());
            return Err(Status::invalid_argument(format!(
                "invalid gRPC framing: the body ended {} bytes short of a {len}-byte message",
                self.payload_left
            )));
        }
        Ok(())
    }
}

/// A gRPC request body whose framing is checked before tonic's decoder sees it: a bad
/// prefix or a body that ends inside a message fails the body with the [`Status`] (which
/// tonic passes on as the call's status), and `on_error` is told once.
pub(crate) struct FramedBody<B, F> {
    inner: B,
    scanner: FrameScanner,
    on_error: Option<F>,
}

impl<B, F: FnOnce(&Status)> FramedBody<B, F> {
    pub fn new(inner: B, on_error: F) -> Self {
        FramedBody {
            inner,
            scanner: FrameScanner::default(),
            on_error: Some(on_error),
        }
    }

    fn fail(&mut self, status: Status) -> Poll<Option<Result<Frame<Bytes>, axum::BoxError>>> {
        if let Some(f) = self.on_error.take() {
            f(&status);
        }
        Poll::Ready(Some(Err(Box::new(status))))
    }
}

impl<B, F> Body for FramedBody<B, F>
where
    B: Body<Data = Bytes> + Unpin,
    B::Error: Into<axum::BoxError>,
    F: FnOnce(&Status) + Unpin,
{
    type Data = Bytes;
    type Error = axum::BoxError;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = self.get_mut();
        if this.on_error.is_none() {
            return Poll::Ready(None); // failed before
        }
        match std::task::ready!(Pin::new(&mut this.inner).poll_frame(cx)) {
            Some(Ok(frame)) => {
                if let Some(data) = frame.data_ref() {
                    if let Err(status) = this.scanner.feed(data) {
                        return this.fail(status);
                    }
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Some(Err(e)) => Poll::Ready(Some(Err(e.into()))),
            None => match this.scanner.finish() {
                Ok(()) => Poll::Ready(None),
                Err(status) => this.fail(status),
            },
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(flag: u8, payload: &[u8]) -> Vec<u8> {
        let mut v = vec![flag];
        v.extend((payload.len() as u32).to_be_bytes());
        v.extend(payload);
        v
    }

    #[test]
    fn message_boundaries_are_found_across_chunks() {
        let mut body = frame(0, b"hello");
        body.extend(frame(0, b""));
        body.extend(frame(0, &[7; 300]));
        for split in 1..body.len() {
            let mut s = FrameScanner::default();
            let mut completed = 0;
            for chunk in body.chunks(split) {
                completed += s.feed(chunk).unwrap().completed;
            }
            assert_eq!(completed, 3, "chunks of {split}");
            assert!(!s.mid_message());
            s.finish().unwrap();
        }
        let mut s = FrameScanner::default();
        s.feed(&body[..12]).unwrap();
        assert!(s.mid_message());
        assert_eq!(
            s.partial_bytes(),
            2,
            "the empty message's first 2 prefix bytes"
        );
    }

    #[test]
    fn bad_flags_and_truncated_bodies_are_refused() {
        let e = FrameScanner::default().feed(&frame(2, b"x")).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("compressed flag 2"), "{}", e.message());
        let e = FrameScanner::default().feed(&frame(1, b"x")).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Internal);
        assert!(e.message().contains("grpc-encoding"), "{}", e.message());
        let mut s = FrameScanner::default();
        s.feed(&frame(0, b"hello")[..7]).unwrap();
        let e = s.finish().unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(
            e.message().contains("3 bytes short of a 5-byte message"),
            "{}",
            e.message()
        );
        let mut s = FrameScanner::default();
        s.feed(&[0, 0]).unwrap();
        assert!(s.finish().unwrap_err().message().contains("2 bytes into"));
    }
}
