//! NumPy `.npy` arrays (format versions 1–3), as stored in webdataset shards and `.npz` archives.
//!
//! Only what the datasets use: little-endian (or byte-sized) booleans, integers and floats, in C or
//! Fortran order. Fortran-ordered arrays are transposed to C order on reading, so `data` is always
//! row-major over `shape`.

/// The element values of an array, in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub enum NpyData {
    U8(Vec<u8>),
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

/// What is wrong with an `.npy` buffer; the caller adds which file or member it came from.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NpyError {
    #[error("not a .npy array (no \\x93NUMPY magic)")]
    Magic,
    #[error("unsupported .npy format version {0}")]
    Version(u8),
    #[error("malformed .npy header: {0}")]
    Header(String),
    #[error("unsupported .npy dtype {0:?} (supported: bool, u1/u2/u4/u8, i1/i2/i4/i8, f4, f8)")]
    Dtype(String),
    #[error(".npy payload holds {got} bytes, shape {shape:?} of {descr} needs {need}")]
    Size {
        got: usize,
        need: usize,
        shape: Vec<usize>,
        descr: String,
    },
}

impl NpyArray {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values as u8 when the array is u8 (or bool).
    pub fn as_u8(&self) -> Option<&[u8]> {
        match &self.data {
            NpyData::U8(v) => Some(v),
            _ => None,
        }
    }

    /// Integer arrays as i64 (floats are refused: silently truncating them would hide a wrong field).
    pub fn to_i64(&self) -> Option<Vec<i64>> {
        match &self.data {
            NpyData::U8(v) => Some(v.iter().map(|&x| x as i64).collect()),
            NpyData::I64(v) => Some(v.clone()),
            NpyData::F32(_) | NpyData::F64(_) => None,
        }
    }

    /// Any numeric array as f32.
    pub fn to_f32(&self) -> Vec<f32> {
        match &self.data {
            NpyData::U8(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::I64(v) => v.iter().map(|&x| x as f32).collect(),
            NpyData::F32(v) => v.clone(),
            NpyData::F64(v) => v.iter().map(|&x| x as f32).collect(),
        }
    }
}

/// Parse a whole `.npy` buffer.
pub fn parse(bytes: &[u8]) -> Result<NpyArray, NpyError> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(NpyError::Magic);
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            let b = bytes
                .get(8..12)
                .ok_or_else(|| NpyError::Header("cut short".into()))?;
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
        }
        v => return Err(NpyError::Version(v)),
    };
    let header = bytes
        .get(start..start + header_len)
        .ok_or_else(|| NpyError::Header("cut short".into()))?;
    let header = std::str::from_utf8(header).map_err(|_| NpyError::Header("not text".into()))?;
    let descr = dict_value(header, "descr")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"').to_string();
    let fortran = match dict_value(header, "fortran_order")?.as_str() {
        "True" => true,
        "False" => false,
        other => return Err(NpyError::Header(format!("fortran_order = {other}"))),
    };
    let shape = parse_shape(&dict_value(header, "shape")?)?;
    let payload = &bytes[start + header_len..];
    let n: usize = shape.iter().product();

    let (endian, kind, size) = split_descr(&descr)?;
    let need = n * size;
    if payload.len() < need {
        return Err(NpyError::Size {
            got: payload.len(),
            need,
            shape,
            descr,
        });
    }
    let payload = &payload[..need];
    if endian == '>' && size > 1 {
        return Err(NpyError::Dtype(descr));
    }
    let data = match (kind, size) {
        ('b' | 'u', 1) => NpyData::U8(payload.to_vec()),
        ('i', 1) => NpyData::I64(payload.iter().map(|&b| b as i8 as i64).collect()),
        ('u' | 'i', 2 | 4 | 8) => NpyData::I64(
            payload
                .chunks_exact(size)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b[..size].copy_from_slice(c);
                    let v = u64::from_le_bytes(b);
                    if kind == 'i' {
                        // Sign-extend from `size` bytes.
                        let shift = 64 - 8 * size as u32;
                        ((v << shift) as i64) >> shift
                    } else {
                        v as i64
                    }
                })
                .collect(),
        ),
        ('f', 4) => NpyData::F32(
            payload
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        ('f', 8) => NpyData::F64(
            payload
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8-byte chunk")))
                .collect(),
        ),
        _ => return Err(NpyError::Dtype(descr)),
    };
    let data = if fortran && shape.len() > 1 {
        to_c_order(data, &shape)
    } else {
        data
    };
    Ok(NpyArray { shape, data })
}

/// The text after `'key':` in the header dict, up to the next top-level comma or closing brace.
fn dict_value(header: &str, key: &str) -> Result<String, NpyError> {
    let pat_single = format!("'{key}'");
    let pat_double = format!("\"{key}\"");
    let pos = header
        .find(&pat_single)
        .or_else(|| header.find(&pat_double))
        .ok_or_else(|| NpyError::Header(format!("no '{key}' in {header:?}")))?;
    let rest = header[pos + key.len() + 2..].trim_start();
    let rest = rest
        .strip_prefix(':')
        .ok_or_else(|| NpyError::Header(format!("no ':' after '{key}'")))?
        .trim_start();
    let mut depth = 0i32;
    for (i, ch) in rest.char_indices() {
        match ch {
            '(' | '[' => depth += 1,
            ')' | ']' => {
                depth -= 1;
                if depth == 0 {
                    return Ok(rest[..=i].trim().to_string());
                }
            }
            ',' | '}' if depth == 0 => return Ok(rest[..i].trim().to_string()),
            _ => {}
        }
    }
    Err(NpyError::Header(format!("unterminated value for '{key}'")))
}

fn parse_shape(text: &str) -> Result<Vec<usize>, NpyError> {
    let inner = text
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .ok_or_else(|| NpyError::Header(format!("shape {text:?} is not a tuple")))?;
    inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.trim_end_matches('L').parse::<usize>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| NpyError::Header(format!("shape {text:?}")))
}

/// `'<f4'` → ('<', 'f', 4); `'|b1'` → ('|', 'b', 1).
fn split_descr(descr: &str) -> Result<(char, char, usize), NpyError> {
    let mut chars = descr.chars();
    let (endian, kind) = match (chars.next(), chars.next()) {
        (Some(e @ ('<' | '>' | '|' | '=')), Some(k)) => (e, k),
        _ => return Err(NpyError::Dtype(descr.to_string())),
    };
    let size = chars
        .as_str()
        .parse::<usize>()
        .map_err(|_| NpyError::Dtype(descr.to_string()))?;
    Ok((endian, kind, size))
}

/// Reorder column-major values to row-major over the same shape.
fn to_c_order(data: NpyData, shape: &[usize]) -> NpyData {
    fn reorder<T: Copy>(v: &[T], shape: &[usize]) -> Vec<T> {
        let n = v.len();
        let nd = shape.len();
        let mut out = Vec::with_capacity(n);
        let mut idx = vec![0usize; nd];
        // Fortran strides: the first axis varies fastest.
        let mut fstride = vec![1usize; nd];
        for d in 1..nd {
            fstride[d] = fstride[d - 1] * shape[d - 1];
        }
        for _ in 0..n {
            let off: usize = idx.iter().zip(&fstride).map(|(i, s)| i * s).sum();
            out.push(v[off]);
            // Advance the C-order index: last axis fastest.
            for d in (0..nd).rev() {
                idx[d] += 1;
                if idx[d] < shape[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        out
    }
    match data {
        NpyData::U8(v) => NpyData::U8(reorder(&v, shape)),
        NpyData::I64(v) => NpyData::I64(reorder(&v, shape)),
        NpyData::F32(v) => NpyData::F32(reorder(&v, shape)),
        NpyData::F64(v) => NpyData::F64(reorder(&v, shape)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(header: &str, payload: &[u8]) -> Vec<u8> {
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(payload);
        out
    }

    #[test]
    fn fortran_order_is_transposed_to_c_order() {
        // A 2x3 array [[1,2,3],[4,5,6]] stored column-major is 1 4 2 5 3 6.
        let b = npy(
            "{'descr': '|u1', 'fortran_order': True, 'shape': (2, 3), }\n",
            &[1, 4, 2, 5, 3, 6],
        );
        let a = parse(&b).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.as_u8().unwrap(), &[1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn signed_integers_and_floats_decode() {
        let mut p = Vec::new();
        for v in [-1i64, 7] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        let a = parse(&npy(
            "{'descr': '<i8', 'fortran_order': False, 'shape': (2,), }\n",
            &p,
        ))
        .unwrap();
        assert_eq!(a.to_i64().unwrap(), vec![-1, 7]);
        let p: Vec<u8> = (-3i16).to_le_bytes().to_vec();
        let a = parse(&npy(
            "{'descr': '<i2', 'fortran_order': False, 'shape': (1,), }\n",
            &p,
        ))
        .unwrap();
        assert_eq!(a.to_i64().unwrap(), vec![-3]);
        let p: Vec<u8> = [0.5f32, -2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let a = parse(&npy(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 2), }\n",
            &p,
        ))
        .unwrap();
        assert_eq!(a.to_f32(), vec![0.5, -2.0]);
        assert_eq!(a.to_i64(), None);
    }

    #[test]
    fn short_payload_and_bad_magic_are_errors() {
        let b = npy(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }\n",
            &[0; 8],
        );
        assert!(matches!(
            parse(&b),
            Err(NpyError::Size {
                got: 8,
                need: 12,
                ..
            })
        ));
        assert_eq!(parse(b"hello world"), Err(NpyError::Magic));
    }
}
