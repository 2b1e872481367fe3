//! The gRPC codecs: prost's encoding, but a message that does not decode is the client's mistake
//! (`INVALID_ARGUMENT`), not the server's (`INTERNAL`, tonic's default). [`RequestCodec`] is what the generated
//! service uses for its small messages; [`RawCodec`] passes the heavy requests (Plan, PlanStream, Score,
//! ScoreBatch) on as bytes, to be decoded on the CPU pool after admission.

use std::marker::PhantomData;

use bytes::{Buf, Bytes};
use prost::Message;
use tonic::{
    Status,
    codec::{BufferSettings, Codec, DecodeBuf, Decoder},
};
use tonic_prost::ProstEncoder;

/// The message prefix of every decode failure this module reports (the gRPC edge recognises and counts them).
pub const DECODE_ERROR_PREFIX: &str = "request message does not decode";

/// A decode failure as the status a client gets.
pub fn decode_error(e: &prost::DecodeError) -> Status {
    Status::invalid_argument(format!("{DECODE_ERROR_PREFIX}: {e}"))
}

/// Decodes one whole frame: the frame's bytes are consumed whatever happens, so the next frame starts where
/// it should.
fn decode_frame<U: Message + Default>(buf: &mut DecodeBuf<'_>) -> Result<U, Status> {
    let bytes = buf.copy_to_bytes(buf.remaining());
    U::decode(bytes).map_err(|e| decode_error(&e))
}

/// prost's codec with decode failures as `INVALID_ARGUMENT`.
pub struct RequestCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for RequestCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

/// The decoder of [`RequestCodec`].
pub struct RequestDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for RequestDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        decode_frame(buf).map(Some)
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

impl<T, U> Codec for RequestCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = RequestDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        RequestDecoder(PhantomData)
    }
}

/// A codec that hands each request frame on undecoded, as the bytes it arrived in (decompressed), so the
/// service can admit the request first and decode it on the CPU pool ([`crate::serve::Service::decode_proto`]).
/// Reading a frame never fails in it, so a PlanStream frame that does not decode is answered in its place.
pub struct RawCodec<T>(PhantomData<T>);

impl<T> Default for RawCodec<T> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

/// The decoder of [`RawCodec`].
pub struct RawDecoder;

impl Decoder for RawDecoder {
    type Item = Bytes;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<Bytes>, Status> {
        Ok(Some(buf.copy_to_bytes(buf.remaining())))
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::default()
    }
}

impl<T> Codec for RawCodec<T>
where
    T: Message + Send + 'static,
{
    type Encode = T;
    type Decode = Bytes;
    type Encoder = ProstEncoder<T>;
    type Decoder = RawDecoder;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        RawDecoder
    }
}
