//! Loading module parameters from a safetensors file in the layout another library wrote
//! (PyTorch's `state_dict`, Hugging Face `save_pretrained`, torchvision), and hashing it for
//! lineage.
//!
//! A [`ModuleMapper`] walks the burn module; each parameter's path (`blocks.0.attn.query.weight`)
//! is turned into the file's tensor name by a [`Naming`], and the tensor is converted from the
//! PyTorch convention: `Linear` weights are `[out, in]` there and `[in, out]` in burn,
//! `LayerNorm`'s and `BatchNorm`'s `weight`/`bias` are burn's `gamma`/`beta` (running
//! statistics keep their names). Every miss or mismatch is collected
//! and reported with the file and tensor names; nothing is loaded partially.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::prelude::*;
use safetensors::{Dtype, SafeTensors};
use sha2::{Digest, Sha256};

use crate::error::{Result, TrainError};

/// Tensors of one safetensors file, converted to f32.
#[derive(Debug, Clone)]
pub struct WeightFile {
    path: PathBuf,
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    sha256: String,
}

impl WeightFile {
    /// Reads and parses `path`; F32, F64, F16 and BF16 tensors are kept (as f32), others
    /// (integer buffers such as BatchNorm's `num_batches_tracked`) are skipped.
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| TrainError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(path, &bytes)
    }

    /// Parses the bytes of a safetensors file; `path` names it in errors.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let file = SafeTensors::deserialize(bytes).map_err(|e| TrainError::WeightsFile {
            path: path.to_path_buf(),
            reason: format!("not a safetensors file: {e}"),
        })?;
        let mut tensors = HashMap::new();
        for (name, view) in file.tensors() {
            let data = view.data();
            let values: Vec<f32> = match view.dtype() {
                Dtype::F32 => le(data, f32::from_le_bytes),
                Dtype::F64 => le(data, |b: [u8; 8]| f64::from_le_bytes(b) as f32),
                Dtype::F16 => le(data, |b: [u8; 2]| half_to_f32(u16::from_le_bytes(b))),
                Dtype::BF16 => le(data, |b: [u8; 2]| {
                    f32::from_bits(u32::from(u16::from_le_bytes(b)) << 16)
                }),
                Dtype::U8 => data.iter().map(|&b| f32::from(b)).collect(),
                _ => continue,
            };
            tensors.insert(name, (view.shape().to_vec(), values));
        }
        let sha256 = hex::encode(Sha256::digest(bytes));
        Ok(WeightFile {
            path: path.to_path_buf(),
            tensors,
            sha256,
        })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// SHA-256 of the file's bytes: the lineage of what is computed with these weights.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    /// A tensor's shape and values.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// The tensor `name`: its shape and values.
    pub fn get(&self, name: &str) -> Option<(&[usize], &[f32])> {
        self.tensors
            .get(name)
            .map(|(shape, values)| (shape.as_slice(), values.as_slice()))
    }

    /// Loads every parameter of `module` from this file, naming tensors with `naming`.
    pub fn load<M: Module>(&self, module: M, naming: &dyn Naming) -> Result<M> {
        let mut mapper = Loader {
            file: self,
            naming,
            path: Vec::new(),
            containers: Vec::new(),
            errors: Vec::new(),
        };
        let module = module.map(&mut mapper);
        match mapper.errors.into_iter().next() {
            Some(error) => Err(error),
            None => Ok(module),
        }
    }
}

/// Maps a burn parameter path to the tensor name in a file.
pub trait Naming {
    /// `path` is burn's, with PyTorch's leaf names already substituted (`weight`/`bias` for
    /// a LayerNorm's `gamma`/`beta`).
    fn name(&self, path: &str) -> String;
}

/// The file's names are burn's paths (PyTorch leaf names), with an optional prefix.
#[derive(Debug, Clone, Default)]
pub struct SamePaths {
    /// Prepended to every name (`"weight."` for the CPM reference fixture).
    pub prefix: String,
}

impl Naming for SamePaths {
    fn name(&self, path: &str) -> String {
        format!("{}{path}", self.prefix)
    }
}

struct Loader<'a> {
    file: &'a WeightFile,
    naming: &'a dyn Naming,
    path: Vec<String>,
    containers: Vec<String>,
    errors: Vec<TrainError>,
}

/// PyTorch's name of a parameter (its path with PyTorch's leaf: `weight`/`bias` for a norm's
/// `gamma`/`beta`) and whether PyTorch holds it transposed (a `Linear` weight: `[out, in]`).
fn torch_path(path: &[String], containers: &[String]) -> (String, bool) {
    let container = containers.last().map(String::as_str).unwrap_or("");
    let leaf = path.last().map(String::as_str).unwrap_or("");
    let (torch_leaf, transpose) = match (container, leaf) {
        ("Struct:LayerNorm" | "Struct:BatchNorm", "gamma") => ("weight", false),
        ("Struct:LayerNorm" | "Struct:BatchNorm", "beta") => ("bias", false),
        ("Struct:Linear", "weight") => ("weight", true),
        (_, leaf) => (leaf, false),
    };
    let mut torch = path.to_vec();
    if let Some(last) = torch.last_mut() {
        *last = torch_leaf.to_string();
    }
    (torch.join("."), transpose)
}

/// One tensor of a PyTorch `state_dict`: its name, shape (PyTorch's) and values (row-major).
pub type TorchTensor = (String, Vec<usize>, Vec<f32>);

/// `module`'s float parameters as PyTorch's `state_dict` holds them: named by `naming` from
/// their paths with PyTorch's leaf names, `Linear` weights transposed to `[out, in]`. The
/// inverse of [`WeightFile::load`]: a file of these loads back into the same module unchanged.
pub fn torch_tensors<M: Module>(module: &M, naming: &dyn Naming) -> Result<Vec<TorchTensor>> {
    let mut visitor = Collector {
        naming,
        path: Vec::new(),
        containers: Vec::new(),
        tensors: Vec::new(),
        error: None,
    };
    module.visit(&mut visitor);
    match visitor.error {
        Some(error) => Err(error),
        None => Ok(visitor.tensors),
    }
}

/// Writes `tensors` as a safetensors file (F32, little-endian) with `metadata` in its header.
pub fn write_safetensors(
    path: &Path,
    tensors: &[TorchTensor],
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, values)| values.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), data)| {
            safetensors::tensor::TensorView::new(Dtype::F32, shape.clone(), data)
                .map(|view| (name.clone(), view))
                .map_err(|e| TrainError::WeightsFile {
                    path: path.to_path_buf(),
                    reason: format!("tensor {name}: {e}"),
                })
        })
        .collect::<Result<Vec<_>>>()?;
    let serialized = safetensors::tensor::serialize(views, metadata).map_err(|e| TrainError::WeightsFile {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    std::fs::write(path, serialized).map_err(|source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    })
}

struct Collector<'a> {
    naming: &'a dyn Naming,
    path: Vec<String>,
    containers: Vec<String>,
    tensors: Vec<TorchTensor>,
    error: Option<TrainError>,
}

impl ModuleVisitor for Collector<'_> {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.path.push(name.to_string());
        self.containers.push(container_type.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
        self.containers.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let (torch, transpose) = torch_path(&self.path, &self.containers);
        let tensor = param.val();
        let tensor = if transpose && D == 2 {
            tensor.swap_dims(0, 1)
        } else {
            tensor
        };
        let shape = tensor.dims().to_vec();
        match tensor.into_data().try_to_vec::<f32>() {
            Ok(values) => self.tensors.push((self.naming.name(&torch), shape, values)),
            Err(e) => {
                self.error.get_or_insert(TrainError::WeightsFile {
                    path: PathBuf::from(self.naming.name(&torch)),
                    reason: format!("parameter {}: {e:?}", self.path.join(".")),
                });
            }
        }
    }
}

impl Loader<'_> {
    fn lookup<const D: usize>(&mut self, param: &Param<Tensor<D>>) -> Option<Tensor<D>> {
        let burn_path = self.path.join(".");
        let (torch, transpose) = torch_path(&self.path, &self.containers);
        let name = self.naming.name(&torch);
        let Some((shape, values)) = self.file.get(&name) else {
            self.errors.push(TrainError::MissingTensor {
                path: self.file.path.clone(),
                tensor: name,
                parameter: burn_path,
            });
            return None;
        };
        let target: [usize; D] = param.val().dims();
        let mut expected = target;
        if transpose && D == 2 {
            expected.swap(0, 1);
        }
        if shape != expected {
            self.errors.push(TrainError::TensorMismatch {
                path: self.file.path.clone(),
                tensor: name,
                expected: format!("shape {expected:?} (for `{burn_path}`)"),
                got: format!("shape {shape:?}"),
            });
            return None;
        }
        let device = param.val().device();
        let tensor: Tensor<D> = Tensor::from_data(TensorData::new(values.to_vec(), expected), &device);
        Some(if transpose && D == 2 {
            tensor.swap_dims(0, 1)
        } else {
            tensor
        })
    }
}

impl ModuleMapper for Loader<'_> {
    fn enter_module(&mut self, name: &str, container_type: &str) {
        self.path.push(name.to_string());
        self.containers.push(container_type.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
        self.containers.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        match self.lookup(&param) {
            // Keeps the parameter's id, device and require-grad setting.
            Some(tensor) => {
                let id = param.id;
                param.transform_for_load(tensor, id)
            }
            None => param,
        }
    }
}

/// Little-endian values of `N` bytes each (safetensors' byte order).
fn le<const N: usize>(data: &[u8], convert: impl Fn([u8; N]) -> f32) -> Vec<f32> {
    data.chunks_exact(N)
        .filter_map(|b| <[u8; N]>::try_from(b).ok())
        .map(convert)
        .collect()
}

/// IEEE 754 half to single precision.
fn half_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = u32::from((h >> 10) & 0x1f);
    let mant = u32::from(h & 0x3ff);
    let bits = match (exp, mant) {
        (0, 0) => sign,
        (0, m) => {
            // Subnormal: normalise.
            let mut e = 127 - 15 + 1;
            let mut m = m;
            while m & 0x400 == 0 {
                m <<= 1;
                e -= 1;
            }
            sign | (e << 23) | ((m & 0x3ff) << 13)
        }
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 127 - 15) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_precision_values_convert() {
        assert_eq!(half_to_f32(0x3c00), 1.0);
        assert_eq!(half_to_f32(0xc000), -2.0);
        assert_eq!(half_to_f32(0x0001), 2f32.powi(-24));
        assert!(half_to_f32(0x7c00).is_infinite());
    }

    #[test]
    fn garbage_is_refused_with_the_path() {
        let err = WeightFile::from_bytes(Path::new("w.safetensors"), b"not a file").unwrap_err();
        assert!(
            err.to_string().starts_with("w.safetensors: not a safetensors file"),
            "{err}"
        );
    }
}
