//! The codec every generated service and client uses: prost's, except that a
//! message that is not protobuf is the sender's fault (INVALID_ARGUMENT, as
//! any other bad input) rather than prost's INTERNAL, and is counted.
//!
//! Hand-written because tonic-prost maps every decode error to INTERNAL and
//! has no hook for it; the generated code names this codec (`codec_path`).

use std::marker::PhantomData;
use std::sync::atomic::{AtomicU64, Ordering};

use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::{ProstCodec, ProstDecoder, ProstEncoder};

/// Messages this process could not decode (requests on a server, answers on a client).
static UNDECODABLE: AtomicU64 = AtomicU64::new(0);

/// Messages this process received that were not protobuf of the expected type.
pub fn undecodable_messages() -> u64 {
    UNDECODABLE.load(Ordering::Relaxed)
}

/// [`ProstCodec`] with decode errors answered as INVALID_ARGUMENT and counted.
#[derive(Debug, Clone)]
pub struct Ts2cCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for Ts2cCodec<T, U> {
    fn default() -> Self {
        Self(PhantomData)
    }
}

impl<T, U> Codec for Ts2cCodec<T, U>
where
    T: prost::Message + Send + 'static,
    U: prost::Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = Ts2cDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::raw_encoder(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        Ts2cDecoder(ProstCodec::<T, U>::raw_decoder(BufferSettings::default()))
    }
}

/// [`ProstDecoder`] whose errors are INVALID_ARGUMENT.
#[derive(Debug)]
pub struct Ts2cDecoder<U>(ProstDecoder<U>);

impl<U: prost::Message + Default> Decoder for Ts2cDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        self.0.decode(buf).map_err(|status| {
            UNDECODABLE.fetch_add(1, Ordering::Relaxed);
            Status::invalid_argument(format!(
                "not a {} message: {}",
                std::any::type_name::<U>()
                    .rsplit("::")
                    .next()
                    .unwrap_or("protobuf"),
                status.message()
            ))
        })
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.0.buffer_settings()
    }
}
