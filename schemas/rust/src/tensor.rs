//! `tether.v1.Tensor` <-> Rust vectors (little-endian, row-major).

use crate::v1::{DType, Tensor};
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum TensorError {
    #[error("{field}: dtype {got:?}, expected {expected:?}")]
    DType { field: String, got: i32, expected: DType },
    #[error("{field}: {bytes} bytes do not fit shape {shape:?} (need {need})")]
    Size { field: String, bytes: usize, shape: Vec<u32>, need: usize },
    #[error("{field}: shape {got:?}, expected {expected}")]
    Shape { field: String, got: Vec<u32>, expected: String },
}

pub fn f32_tensor(shape: &[u32], values: &[f32]) -> Tensor {
    debug_assert_eq!(shape.iter().product::<u32>() as usize, values.len());
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Tensor { dtype: DType::DtypeFloat32 as i32, shape: shape.to_vec(), data }
}

pub fn f64_tensor(shape: &[u32], values: &[f64]) -> Tensor {
    debug_assert_eq!(shape.iter().product::<u32>() as usize, values.len());
    let mut data = Vec::with_capacity(values.len() * 8);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Tensor { dtype: DType::DtypeFloat64 as i32, shape: shape.to_vec(), data }
}

pub fn bool_tensor(shape: &[u32], values: &[bool]) -> Tensor {
    Tensor {
        dtype: DType::DtypeBool as i32,
        shape: shape.to_vec(),
        data: values.iter().map(|&b| b as u8).collect(),
    }
}

fn check(t: &Tensor, field: &str, dtype: DType, item: usize) -> Result<usize, TensorError> {
    if t.dtype != dtype as i32 {
        return Err(TensorError::DType { field: field.into(), got: t.dtype, expected: dtype });
    }
    let n: usize = t.shape.iter().map(|&s| s as usize).product();
    if t.data.len() != n * item {
        return Err(TensorError::Size {
            field: field.into(),
            bytes: t.data.len(),
            shape: t.shape.clone(),
            need: n * item,
        });
    }
    Ok(n)
}

/// Values of a float32 tensor, any shape.
pub fn to_f32(t: &Tensor, field: &str) -> Result<Vec<f32>, TensorError> {
    check(t, field, DType::DtypeFloat32, 4)?;
    Ok(t.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Values of a float64 tensor, any shape.
pub fn to_f64(t: &Tensor, field: &str) -> Result<Vec<f64>, TensorError> {
    check(t, field, DType::DtypeFloat64, 8)?;
    Ok(t.data
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("chunks_exact(8)")))
        .collect())
}

/// Values of a bool tensor.
pub fn to_bool(t: &Tensor, field: &str) -> Result<Vec<bool>, TensorError> {
    check(t, field, DType::DtypeBool, 1)?;
    Ok(t.data.iter().map(|&b| b != 0).collect())
}

/// Require a rank-2 shape; `cols` = Some(n) pins the second dimension. Returns (rows, cols).
pub fn matrix_shape(t: &Tensor, field: &str, cols: Option<u32>) -> Result<(usize, usize), TensorError> {
    match (t.shape.as_slice(), cols) {
        ([r, c], Some(want)) if *c == want => Ok((*r as usize, *c as usize)),
        ([r, c], None) => Ok((*r as usize, *c as usize)),
        _ => Err(TensorError::Shape {
            field: field.into(),
            got: t.shape.clone(),
            expected: match cols {
                Some(c) => format!("[rows, {c}]"),
                None => "[rows, cols]".into(),
            },
        }),
    }
}
