//! Reading prediction and GT tensors for the metrics from safetensors files, a range of images
//! at a time. The file is memory-mapped, so scoring a 5,000-image set at 320×320 never holds
//! more than one chunk of decoded values in memory.

use std::path::{Path, PathBuf};

use safetensors::tensor::{SafeTensors, TensorView};
use safetensors::Dtype;

use super::MetricError;

/// A memory-mapped safetensors file.
pub struct TensorFile {
    path: PathBuf,
    mmap: memmap2::Mmap,
}

impl TensorFile {
    pub fn open(path: &Path) -> Result<Self, MetricError> {
        let read = |source| MetricError::Read {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::open(path).map_err(read)?;
        // SAFETY: the map is read-only; a concurrent writer would be a caller error (every
        // file this crate writes is replaced atomically by rename, never modified in place).
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(read)?;
        let this = Self {
            path: path.to_path_buf(),
            mmap,
        };
        this.tensors()?;
        Ok(this)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn tensors(&self) -> Result<SafeTensors<'_>, MetricError> {
        SafeTensors::deserialize(&self.mmap).map_err(|e| MetricError::Format {
            path: self.path.clone(),
            message: e.to_string(),
        })
    }

    /// Dtype and shape of `name`, `None` when the file has no such tensor.
    pub fn info(&self, name: &str) -> Result<Option<(Dtype, Vec<usize>)>, MetricError> {
        let st = self.tensors()?;
        Ok(st
            .tensor(name)
            .ok()
            .map(|v| (v.dtype(), v.shape().to_vec())))
    }

    /// Dtype and shape of `name`, an error naming the file and its tensors when missing.
    pub fn require(&self, name: &str) -> Result<(Dtype, Vec<usize>), MetricError> {
        match self.info(name)? {
            Some(i) => Ok(i),
            None => {
                let st = self.tensors()?;
                let mut names = st.names();
                names.sort_unstable();
                Err(MetricError::MissingTensor {
                    path: self.path.clone(),
                    tensor: name.into(),
                    found: names.join(", "),
                })
            }
        }
    }

    /// The raw little-endian bytes of rows `start..start + n` along dimension 0 of `name`.
    fn rows<'a>(&'a self, view: &TensorView<'a>, start: usize, n: usize) -> &'a [u8] {
        let shape = view.shape();
        let row: usize = shape[1..].iter().product::<usize>() * view.dtype().bitsize() / 8;
        &view.data()[start * row..(start + n) * row]
    }

    fn view(&self, name: &str) -> Result<TensorView<'_>, MetricError> {
        self.require(name)?;
        let st = self.tensors()?;
        Ok(st.tensor(name).expect("checked by require"))
    }

    fn unsupported(&self, name: &str, dtype: Dtype, expected: &str) -> MetricError {
        MetricError::Dtype {
            tensor: format!("{}:{name}", self.path.display()),
            dtype: format!("{dtype:?}"),
            expected: expected.into(),
        }
    }

    /// Rows of a float tensor as f32 (F32, F16, BF16 or F64 on disk).
    pub fn read_f32(&self, name: &str, start: usize, n: usize) -> Result<Vec<f32>, MetricError> {
        let view = self.view(name)?;
        let b = self.rows(&view, start, n);
        Ok(match view.dtype() {
            Dtype::F32 => b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::F64 => b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect(),
            Dtype::F16 => b
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => b
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            d => return Err(self.unsupported(name, d, "F32, F16, BF16 or F64")),
        })
    }

    /// Rows of a mask tensor as 0/1 bytes: a value counts when it is > 0 (OCLF `target > 0`).
    pub fn read_mask(&self, name: &str, start: usize, n: usize) -> Result<Vec<u8>, MetricError> {
        let view = self.view(name)?;
        let b = self.rows(&view, start, n);
        let pos = |x: bool| x as u8;
        Ok(match view.dtype() {
            Dtype::U8 | Dtype::BOOL => b.iter().map(|&v| pos(v > 0)).collect(),
            Dtype::I64 => b
                .chunks_exact(8)
                .map(|c| pos(i64::from_le_bytes(c.try_into().unwrap()) > 0))
                .collect(),
            Dtype::I32 => b
                .chunks_exact(4)
                .map(|c| pos(i32::from_le_bytes(c.try_into().unwrap()) > 0))
                .collect(),
            Dtype::F32 => b
                .chunks_exact(4)
                .map(|c| pos(f32::from_le_bytes(c.try_into().unwrap()) > 0.0))
                .collect(),
            d => return Err(self.unsupported(name, d, "U8, BOOL, I32, I64 or F32")),
        })
    }

    /// Rows of an integer tensor as i64 (I64, I32 or U8 on disk).
    pub fn read_i64(&self, name: &str, start: usize, n: usize) -> Result<Vec<i64>, MetricError> {
        let view = self.view(name)?;
        let b = self.rows(&view, start, n);
        Ok(match view.dtype() {
            Dtype::I64 => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::I32 => b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
            Dtype::U8 => b.iter().map(|&v| v as i64).collect(),
            d => return Err(self.unsupported(name, d, "I64, I32 or U8")),
        })
    }
}
