//! The gRPC codec: prost's, except that a request message that does not decode is the
//! client's error. prost's codec answers it with INTERNAL; this one with
//! INVALID_ARGUMENT and `pmg-error-type: malformed_message`, as the JSON side answers
//! malformed JSON with a 400. Framing errors (a length prefix that lies, a compression
//! flag) stay tonic's own statuses. `build.rs` makes the generated code use this codec;
//! `tests/grpc_abuse.rs` checks it on the wire.

use super::error::ApiError;
use std::marker::PhantomData;
use tonic::codec::{BufferSettings, DecodeBuf, Decoder};
use tonic::Status;
use tonic_prost::{ProstCodec, ProstDecoder, ProstEncoder};

/// prost's codec with [`MessageDecoder`] for decoding.
#[derive(Debug, Clone, Copy)]
pub struct Codec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for Codec<T, U> {
    fn default() -> Self {
        Codec(PhantomData)
    }
}

impl<T, U> tonic::codec::Codec for Codec<T, U>
where
    T: prost::Message + Send + 'static,
    U: prost::Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = MessageDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::default().encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        MessageDecoder(ProstCodec::<T, U>::default().decoder())
    }
}

/// prost's decoder, whose failures are INVALID_ARGUMENT.
#[derive(Debug)]
pub struct MessageDecoder<U>(ProstDecoder<U>);

impl<U: prost::Message + Default> Decoder for MessageDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        self.0.decode(buf).map_err(|status| {
            ApiError::MalformedMessage {
                message: format!("malformed protobuf message: {}", status.message()),
            }
            .to_status()
        })
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.0.buffer_settings()
    }
}
