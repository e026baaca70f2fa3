//! Named tensors and string metadata in safetensors files: checkpoints of
//! nets, optimiser states, alpha and counters, loadable from Python with the
//! `safetensors` package.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::{Dtype, View};

use crate::error::{Error, Result};
use crate::mlp::{Mlp, MlpShape};
use crate::real::Real;

/// One stored tensor (little-endian bytes).
#[derive(Clone, Debug, PartialEq)]
struct Tensor {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl View for &Tensor {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// An in-memory checkpoint: tensors by name plus string metadata.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Checkpoint {
    tensors: BTreeMap<String, Tensor>,
    metadata: BTreeMap<String, String>,
}

impl Checkpoint {
    /// Stores `data` under `name` with `shape`.
    pub fn put<T: Real>(&mut self, name: impl Into<String>, shape: &[usize], data: &[T]) {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        self.tensors.insert(
            name.into(),
            Tensor {
                dtype: T::DTYPE,
                shape: shape.to_vec(),
                bytes: bytemuck::cast_slice(data).to_vec(),
            },
        );
    }

    /// Copies tensor `name` into `dst`, which must have exactly its length and dtype.
    ///
    /// # Errors
    /// [`Error::Format`] when the tensor is missing or of another dtype or size.
    pub fn get_into<T: Real>(&self, name: &str, dst: &mut [T]) -> Result<()> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| Error::Format(format!("checkpoint has no tensor {name}")))?;
        if t.dtype != T::DTYPE {
            return Err(Error::Format(format!(
                "tensor {name} is {:?}, expected {:?}",
                t.dtype,
                T::DTYPE
            )));
        }
        let want = std::mem::size_of_val(dst);
        if t.bytes.len() != want {
            return Err(Error::Format(format!(
                "tensor {name} has {} bytes, expected {want} (shape {:?})",
                t.bytes.len(),
                t.shape
            )));
        }
        bytemuck::cast_slice_mut(dst).copy_from_slice(&t.bytes);
        Ok(())
    }

    /// Tensor `name` as a new vector of `len` values.
    ///
    /// # Errors
    /// As [`Checkpoint::get_into`].
    pub fn get<T: Real>(&self, name: &str, len: usize) -> Result<Vec<T>> {
        let mut v = vec![T::zero(); len];
        self.get_into(name, &mut v)?;
        Ok(v)
    }

    /// Shape of tensor `name`, if present.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|t| t.shape.as_slice())
    }

    /// The shape of an MLP stored by [`Checkpoint::put_mlp`] under `prefix`,
    /// read from its weight tensors.
    ///
    /// # Errors
    /// [`Error::Format`] when there is no such net or its layers do not chain.
    pub fn mlp_shape(&self, prefix: &str) -> Result<MlpShape> {
        let mut sizes: Vec<usize> = Vec::new();
        while let Some(shape) = self.shape(&format!(
            "{prefix}.{}.weight",
            sizes.len().saturating_sub(1)
        )) {
            let &[out, inp] = shape else {
                return Err(Error::Format(format!(
                    "{prefix}: weight of rank {}",
                    shape.len()
                )));
            };
            match sizes.last() {
                None => sizes.extend([inp, out]),
                Some(&prev) if prev == inp => sizes.push(out),
                Some(&prev) => {
                    return Err(Error::Format(format!(
                        "{prefix}: layer {} takes {inp} inputs after a layer of {prev}",
                        sizes.len() - 1
                    )));
                }
            }
        }
        let [input, hidden @ .., output] = sizes.as_slice() else {
            return Err(Error::Format(format!("checkpoint has no net {prefix}")));
        };
        MlpShape::new(*input, hidden, *output)
    }

    /// Names of all tensors, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// Sets a metadata entry.
    pub fn set_meta(&mut self, key: impl Into<String>, value: impl ToString) {
        self.metadata.insert(key.into(), value.to_string());
    }

    /// Reads and parses a metadata entry.
    ///
    /// # Errors
    /// [`Error::Format`] when it is missing or does not parse.
    pub fn meta<V: std::str::FromStr>(&self, key: &str) -> Result<V> {
        let raw = self
            .metadata
            .get(key)
            .ok_or_else(|| Error::Format(format!("checkpoint has no metadata {key}")))?;
        raw.parse()
            .map_err(|_| Error::Format(format!("metadata {key} = {raw:?} does not parse")))
    }

    /// Stores an MLP layer by layer as `{prefix}.{l}.weight` (PyTorch's `[out, in]`)
    /// and `{prefix}.{l}.bias`.
    pub fn put_mlp<T: Real>(&mut self, prefix: &str, net: &Mlp<T>) {
        let shape = net.shape();
        let sizes = shape.sizes();
        let torch = shape.to_torch_layout(net.params());
        for l in 0..shape.num_layers() {
            let (fan_in, fan_out) = (sizes[l], sizes[l + 1]);
            self.put(
                format!("{prefix}.{l}.weight"),
                &[fan_out, fan_in],
                &torch[shape.weight_range(l)],
            );
            self.put(
                format!("{prefix}.{l}.bias"),
                &[fan_out],
                &torch[shape.bias_range(l)],
            );
        }
    }

    /// Loads an MLP stored by [`Checkpoint::put_mlp`] into `net` (same shape).
    ///
    /// # Errors
    /// [`Error::Format`] when a layer is missing or has another shape.
    pub fn get_mlp_into<T: Real>(&self, prefix: &str, net: &mut Mlp<T>) -> Result<()> {
        let shape: MlpShape = net.shape().clone();
        let mut torch = vec![T::zero(); shape.num_params()];
        for l in 0..shape.num_layers() {
            self.get_into(
                &format!("{prefix}.{l}.weight"),
                &mut torch[shape.weight_range(l)],
            )?;
            self.get_into(
                &format!("{prefix}.{l}.bias"),
                &mut torch[shape.bias_range(l)],
            )?;
        }
        net.params_mut()
            .copy_from_slice(&shape.from_torch_layout(&torch));
        Ok(())
    }

    /// The checkpoint as safetensors bytes (for the wire: `Learner.GetPolicy`).
    ///
    /// # Errors
    /// [`Error::Format`] on a serialisation failure.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let tensors = self.tensors.iter().map(|(k, t)| (k.as_str(), t));
        let plain =
            safetensors::serialize(tensors, None).map_err(|e| Error::Format(e.to_string()))?;
        if self.metadata.is_empty() {
            return Ok(plain);
        }
        with_sorted_metadata(&plain, &self.metadata)
    }

    /// Parses safetensors bytes.
    ///
    /// # Errors
    /// [`Error::Format`] when they are not safetensors.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        Self::parse(bytes, "bytes")
    }

    /// Writes the checkpoint atomically (a temporary file renamed over `path`).
    ///
    /// # Errors
    /// [`Error::Io`] when the file cannot be written; [`Error::Format`] on a serialisation failure.
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, self.to_bytes()?).map_err(|e| Error::io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    }

    /// Reads a checkpoint written by [`Checkpoint::save`] (or any safetensors file).
    ///
    /// # Errors
    /// [`Error::Io`] when the file cannot be read; [`Error::Format`] when it is not safetensors.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&bytes, &path.display().to_string())
    }

    fn parse(bytes: &[u8], origin: &str) -> Result<Self> {
        let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::Format(format!("{origin}: {e}")))?;
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| Error::Format(format!("{origin}: {e}")))?;
        let mut ck = Self::default();
        if let Some(meta) = header.metadata() {
            ck.metadata = meta.clone().into_iter().collect();
        }
        for (name, view) in st.tensors() {
            ck.tensors.insert(
                name,
                Tensor {
                    dtype: view.dtype(),
                    shape: view.shape().to_vec(),
                    bytes: view.data().to_vec(),
                },
            );
        }
        Ok(ck)
    }
}

impl Checkpoint {
    /// Stores Adam's moments as `{prefix}.m`, `{prefix}.v` and its step count as metadata.
    pub fn put_adam<T: Real>(&mut self, prefix: &str, adam: &crate::adam::Adam<T>) {
        self.put(format!("{prefix}.m"), &[adam.m.len()], &adam.m);
        self.put(format!("{prefix}.v"), &[adam.v.len()], &adam.v);
        self.set_meta(format!("{prefix}.t"), adam.t);
    }

    /// Restores Adam state stored by [`Checkpoint::put_adam`].
    ///
    /// # Errors
    /// [`Error::Format`] when an entry is missing or sized for another net.
    pub fn get_adam_into<T: Real>(
        &self,
        prefix: &str,
        adam: &mut crate::adam::Adam<T>,
    ) -> Result<()> {
        self.get_into(&format!("{prefix}.m"), &mut adam.m)?;
        self.get_into(&format!("{prefix}.v"), &mut adam.v)?;
        adam.t = self.meta(&format!("{prefix}.t"))?;
        Ok(())
    }

    /// Stores a ChaCha RNG's exact position, so a resumed run draws the same noise.
    pub fn put_rng(&mut self, prefix: &str, rng: &rand_chacha::ChaCha8Rng) {
        let seed: String = rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
        self.set_meta(format!("{prefix}.seed"), seed);
        self.set_meta(format!("{prefix}.stream"), rng.get_stream());
        self.set_meta(format!("{prefix}.word_pos"), rng.get_word_pos());
    }

    /// Restores an RNG stored by [`Checkpoint::put_rng`].
    ///
    /// # Errors
    /// [`Error::Format`] when an entry is missing or malformed.
    pub fn get_rng(&self, prefix: &str) -> Result<rand_chacha::ChaCha8Rng> {
        use rand::SeedableRng;
        let hex: String = self.meta(&format!("{prefix}.seed"))?;
        let mut seed = [0u8; 32];
        if hex.len() != 64 {
            return Err(Error::Format(format!("{prefix}.seed is not 32 hex bytes")));
        }
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16)
                .map_err(|_| Error::Format(format!("{prefix}.seed is not hex")))?;
        }
        let mut rng = rand_chacha::ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.meta(&format!("{prefix}.stream"))?);
        rng.set_word_pos(self.meta(&format!("{prefix}.word_pos"))?);
        Ok(rng)
    }
}

/// Splices `metadata`, in key order, into the header of safetensors bytes written
/// without any, as the header's first entry.
///
/// The safetensors crate takes metadata as a `HashMap` and writes it in that
/// map's per-process random order, so two identical checkpoints differed in
/// their bytes (the tensors' entries it already orders by dtype and name).
/// Tensor offsets count from the end of the header, so only the header changes.
fn with_sorted_metadata(plain: &[u8], metadata: &BTreeMap<String, String>) -> Result<Vec<u8>> {
    let malformed = || Error::Format("safetensors header of unexpected form".to_string());
    let len_bytes: [u8; 8] = plain
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .ok_or_else(malformed)?;
    let end = header_end(len_bytes, plain.len() as u64)
        .and_then(|end| usize::try_from(end).ok())
        .ok_or_else(malformed)?;
    let header = std::str::from_utf8(&plain[8..end]).map_err(|_| malformed())?;
    let entries = header.trim_end().strip_prefix('{').ok_or_else(malformed)?;
    let metadata = serde_json::to_string(metadata).map_err(|e| Error::Format(e.to_string()))?;
    let mut spliced = format!("{{\"__metadata__\":{metadata}");
    if entries != "}" {
        spliced.push(',');
    }
    spliced.push_str(entries);
    // The format pads the header with spaces to 8 bytes, so the data stays aligned.
    while spliced.len() % 8 != 0 {
        spliced.push(' ');
    }
    let data = &plain[end..];
    let mut bytes = Vec::with_capacity(8 + spliced.len() + data.len());
    bytes.extend_from_slice(&(spliced.len() as u64).to_le_bytes());
    bytes.extend_from_slice(spliced.as_bytes());
    bytes.extend_from_slice(data);
    Ok(bytes)
}

/// Rewrites, in place, the metadata of a safetensors file that the crate wrote
/// with some (`serialize_to_file`, which streams and so cannot take the splice of
/// [`with_sorted_metadata`]) so that its entries stand in key order.
///
/// The crate writes `__metadata__` as the header's first entry, compact, in its
/// `HashMap`'s per-process random order; the same entries in key order take the
/// same bytes, so only those bytes are written again, and the data stays put.
pub(crate) fn sort_metadata_in_file(path: &Path) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom, Write};

    const PREFIX: &[u8] = b"{\"__metadata__\":";
    let malformed = || {
        Error::Format(format!(
            "{}: safetensors header of unexpected form",
            path.display()
        ))
    };
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut len_bytes = [0u8; 8];
    file.read_exact(&mut len_bytes)
        .map_err(|e| Error::io(path, e))?;
    let header_len = header_end(len_bytes, file_len)
        .and_then(|end| usize::try_from(end - 8).ok())
        .ok_or_else(malformed)?;
    let mut header = vec![0u8; header_len];
    file.read_exact(&mut header)
        .map_err(|e| Error::io(path, e))?;
    let object = header.strip_prefix(PREFIX).ok_or_else(malformed)?;
    let mut entries =
        serde_json::Deserializer::from_slice(object).into_iter::<BTreeMap<String, String>>();
    let metadata = entries
        .next()
        .ok_or_else(malformed)?
        .map_err(|_| malformed())?;
    let written = &object[..entries.byte_offset()];
    let sorted = serde_json::to_vec(&metadata).map_err(|e| Error::Format(e.to_string()))?;
    if sorted.len() != written.len() {
        return Err(malformed());
    }
    file.seek(SeekFrom::Start((8 + PREFIX.len()) as u64))
        .and_then(|_| file.write_all(&sorted))
        .map_err(|e| Error::io(path, e))
}

/// Where the header of a safetensors file of `total` bytes ends (its 8 length
/// bytes, `len_bytes`, then the header), or `None` when that length does not fit
/// in the file: both readers of a header take its length from outside the process.
fn header_end(len_bytes: [u8; 8], total: u64) -> Option<u64> {
    u64::from_le_bytes(len_bytes)
        .checked_add(8)
        .filter(|&end| end <= total)
}

/// A failed safetensors write as the error it is: an I/O error (a full disk, a
/// read-only directory) names the file as such; anything else is a format error.
pub(crate) fn write_error(path: &Path, e: safetensors::SafeTensorError) -> Error {
    match e {
        safetensors::SafeTensorError::IoError(io) => Error::io(path, io),
        e => Error::Format(format!("writing {}: {e}", path.display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn with_metadata(keys: impl Iterator<Item = usize>) -> Checkpoint {
        let mut ck = Checkpoint::default();
        ck.put("w", &[2, 3], &[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]);
        ck.put("b", &[3], &[0.5f64, -0.5, 7.0]);
        for k in keys {
            ck.set_meta(format!("key{k:02}"), k * 7);
        }
        ck
    }

    #[test]
    fn identical_checkpoints_serialise_to_identical_bytes() {
        let forward = with_metadata(0..40).to_bytes().unwrap();
        let backward = with_metadata((0..40).rev()).to_bytes().unwrap();
        assert_eq!(forward, backward);
        assert_eq!(with_metadata(0..40).to_bytes().unwrap(), forward);
        let header_len = u64::from_le_bytes(forward[..8].try_into().unwrap()) as usize;
        assert_eq!(header_len % 8, 0);
        let header = std::str::from_utf8(&forward[8..8 + header_len]).unwrap();
        assert!(header.starts_with(r#"{"__metadata__":{"key00":"0","key01":"7","#));
    }

    #[test]
    fn sorted_metadata_reads_back_through_the_safetensors_crate() {
        let ck = with_metadata(0..40);
        let bytes = ck.to_bytes().unwrap();
        assert_eq!(Checkpoint::from_bytes(&bytes).unwrap(), ck);
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(header.metadata().as_ref().map(HashMap::len), Some(40));
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let w = st.tensor("w").unwrap();
        assert_eq!(w.shape(), &[2, 3]);
        assert_eq!(
            w.data(),
            bytemuck::cast_slice::<f32, u8>(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        );
    }

    #[test]
    fn metadata_without_tensors_and_tensors_without_metadata_round_trip() {
        let mut meta_only = Checkpoint::default();
        meta_only.set_meta("format", "x");
        let bytes = meta_only.to_bytes().unwrap();
        assert_eq!(Checkpoint::from_bytes(&bytes).unwrap(), meta_only);
        let tensors_only = with_metadata(0..0);
        let bytes = tensors_only.to_bytes().unwrap();
        assert_eq!(Checkpoint::from_bytes(&bytes).unwrap(), tensors_only);
    }

    #[test]
    fn a_header_length_past_the_end_of_the_file_is_refused() {
        let len = |n: u64| n.to_le_bytes();
        assert_eq!(header_end(len(16), 24), Some(24));
        assert_eq!(header_end(len(16), 40), Some(24));
        assert_eq!(header_end(len(17), 24), None);
        assert_eq!(header_end(len(u64::MAX), u64::MAX), None);
        assert_eq!(header_end(len(u64::MAX - 7), u64::MAX), None);

        let bytes = with_metadata(0..3).to_bytes().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cut.safetensors");
        std::fs::write(&path, &bytes[..bytes.len() / 4]).unwrap();
        assert!(matches!(
            sort_metadata_in_file(&path),
            Err(Error::Format(_))
        ));
        std::fs::write(&path, &bytes).unwrap();
        sort_metadata_in_file(&path).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
    }
}
