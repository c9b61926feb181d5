//! Writing safetensors files (model weights, the two-step adaptor) that other users can read.
//!
//! The `safetensors` crate's writer (which candle's `save` calls) writes a temporary file
//! and renames it over the target, and its temporary files are created mode 0600: a model
//! directory exported or calibrated by one user is then unreadable to a server running as
//! another (the container's own user), which fails with `Permission denied`. This writer
//! keeps the temporary-and-rename (a file of that name memory-mapped elsewhere is never
//! truncated under its reader, and a crash leaves no half-written file) but creates the
//! temporary file as `File::create` would: mode 0666 less the process's umask.

use candle_core::Tensor;
use safetensors::View;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::model::error::{ModelError, Result};

/// Writes `tensors` (and `metadata`, safetensors' `__metadata__`) to `path`, replacing it.
/// Tensors are laid out in name order.
pub fn save<'a>(
    tensors: impl IntoIterator<Item = (&'a str, &'a Tensor)>,
    metadata: Option<&HashMap<String, String>>,
    path: &Path,
) -> Result<()> {
    let mut tensors: Vec<(&str, &Tensor)> = tensors.into_iter().collect();
    tensors.sort_by(|a, b| a.0.cmp(b.0));
    let header = header(&tensors, metadata).map_err(|e| ModelError::io(path, e))?;
    let tmp = temporary_path(path);
    let written = write(&tmp, &header, &tensors)
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| ModelError::io(path, e)));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// The length-prefixed JSON header, padded with spaces so the data starts 8-byte aligned
/// (as the `safetensors` crate pads it).
fn header(
    tensors: &[(&str, &Tensor)],
    metadata: Option<&HashMap<String, String>>,
) -> std::result::Result<Vec<u8>, serde_json::Error> {
    let mut map = serde_json::Map::new();
    if let Some(m) = metadata {
        map.insert("__metadata__".into(), serde_json::to_value(m)?);
    }
    let mut offset = 0usize;
    for (name, t) in tensors {
        let end = offset + t.data_len();
        map.insert(
            name.to_string(),
            serde_json::json!({
                "dtype": View::dtype(t),
                "shape": t.dims(),
                "data_offsets": [offset, end],
            }),
        );
        offset = end;
    }
    let mut json = serde_json::to_vec(&map)?;
    json.resize(json.len().next_multiple_of(8), b' ');
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&json);
    Ok(out)
}

/// A sibling of `path` (the rename must stay on one file system), unique to this process.
fn temporary_path(path: &Path) -> PathBuf {
    let name = path.file_name().map_or_else(
        || "safetensors".into(),
        |n| n.to_string_lossy().into_owned(),
    );
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

fn write(tmp: &Path, header: &[u8], tensors: &[(&str, &Tensor)]) -> Result<()> {
    let io = |e: std::io::Error| ModelError::io(tmp, e);
    // A leftover of an interrupted run keeps its own mode under `create`; start afresh.
    match std::fs::remove_file(tmp) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(e)),
        _ => {}
    }
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(tmp)
        .map_err(io)?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    out.write_all(header).map_err(io)?;
    for (_, t) in tensors {
        // One tensor's bytes at a time (copied off a GPU if it lives there).
        out.write_all(&View::data(t)).map_err(io)?;
    }
    let file = out.into_inner().map_err(|e| io(e.into_error()))?;
    file.sync_all().map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn round_trips_through_candle_and_the_safetensors_crate() {
        let dev = Device::Cpu;
        let a = Tensor::arange(0f32, 6.0, &dev)
            .unwrap()
            .reshape((2, 3))
            .unwrap();
        let b = Tensor::new(&[7u8, 8, 9], &dev).unwrap();
        let c = Tensor::new(&[1.5f32], &dev)
            .unwrap()
            .to_dtype(DType::BF16)
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.safetensors");
        let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
        save([("b", &b), ("a", &a), ("c", &c)], Some(&meta), &path).unwrap();

        let bytes = std::fs::read(&path).unwrap();
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(header.metadata().as_ref(), Some(&meta));
        let loaded = candle_core::safetensors::load(&path, &dev).unwrap();
        assert_eq!(
            loaded["a"].to_vec2::<f32>().unwrap(),
            a.to_vec2::<f32>().unwrap()
        );
        assert_eq!(loaded["b"].to_vec1::<u8>().unwrap(), vec![7, 8, 9]);
        assert_eq!(loaded["c"].dtype(), DType::BF16);
        let c2: Vec<f32> = loaded["c"].to_dtype(DType::F32).unwrap().to_vec1().unwrap();
        assert_eq!(c2, vec![1.5]);
        // Replacing the file leaves no temporary file behind.
        save([("a", &a)], None, &path).unwrap();
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("t.safetensors")]);
        assert_eq!(
            candle_core::safetensors::load(&path, &dev).unwrap().len(),
            1
        );
    }

    /// The mode `File::create` gives a new file here (0666 less the umask).
    #[cfg(unix)]
    fn created_mode(dir: &Path) -> u32 {
        use std::os::unix::fs::PermissionsExt;
        let probe = dir.join("probe");
        std::fs::File::create(&probe).unwrap();
        let mode = std::fs::metadata(&probe).unwrap().permissions().mode() & 0o777;
        std::fs::remove_file(probe).unwrap();
        mode
    }

    #[cfg(unix)]
    #[test]
    fn files_get_the_mode_file_create_gives() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.safetensors");
        let t = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
        save([("t", &t)], None, &path).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, created_mode(dir.path()), "{mode:o}");
    }
}
