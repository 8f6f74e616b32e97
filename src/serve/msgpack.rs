//! msgpack as openpi's client writes it (`openpi_client/msgpack_numpy.py`, openpi-client 0.1.2):
//! a numpy array is the map `{b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape":
//! [..]}` (keys as msgpack *bin*, the dtype as numpy's `dtype.str`, e.g. `"|u1"`, `"<f4"`), a
//! numpy scalar `{b"__npgeneric__": True, b"data": item, b"dtype": str}`; nothing is pickled.
//!
//! The decoder reads a message that an untrusted client sent, so it bounds what the message can
//! make it allocate: at most [`MAX_ITEMS`] values and [`MAX_DEPTH`] levels of nesting, whatever
//! the lengths the message claims (a million one-byte `nil`s would otherwise become a million
//! 32-byte values), and byte strings are borrowed from the message, never copied. The marker
//! table is rmp's; the encoder is rmp's writers.

use rmp::Marker;

/// Values in one message: an observation map holds a few arrays of a few fields each.
pub const MAX_ITEMS: usize = 4096;
/// Nesting: the observation map, an array's map, its shape.
pub const MAX_DEPTH: usize = 8;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MsgpackError {
    #[error("truncated msgpack: {needed} more bytes needed at byte {at}")]
    Truncated { at: usize, needed: usize },
    #[error("msgpack byte {at}: {message}")]
    Invalid { at: usize, message: String },
    #[error("msgpack nested deeper than {MAX_DEPTH} levels")]
    TooDeep,
    #[error("msgpack message has more than {MAX_ITEMS} values")]
    TooManyItems,
    #[error("{bytes} bytes after the end of the msgpack value")]
    Trailing { bytes: usize },
}

/// One decoded value; strings and byte strings borrow from the message.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    Nil,
    Bool(bool),
    Int(i64),
    UInt(u64),
    Float(f64),
    Str(&'a str),
    Bin(&'a [u8]),
    Array(Vec<Value<'a>>),
    Map(Vec<(Value<'a>, Value<'a>)>),
}

impl<'a> Value<'a> {
    /// A map key as text: openpi's array fields are bin keys, the user's dict keys str ones.
    pub fn key(&self) -> Option<&'a str> {
        match self {
            Value::Str(s) => Some(s),
            Value::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    /// The value under `key` of a map.
    pub fn get(&self, key: &str) -> Option<&Value<'a>> {
        match self {
            Value::Map(m) => m.iter().find(|(k, _)| k.key() == Some(key)).map(|(_, v)| v),
            _ => None,
        }
    }

    /// What kind of value this is, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "a bool",
            Value::Int(_) | Value::UInt(_) => "an integer",
            Value::Float(_) => "a float",
            Value::Str(_) => "a string",
            Value::Bin(_) => "bytes",
            Value::Array(_) => "an array",
            Value::Map(_) => "a map",
        }
    }
}

/// Decode one whole message (nothing may follow the value).
pub fn decode(msg: &[u8]) -> Result<Value<'_>, MsgpackError> {
    let mut r = Reader {
        buf: msg,
        pos: 0,
        items: 0,
    };
    let v = r.value(0)?;
    if r.pos != msg.len() {
        return Err(MsgpackError::Trailing {
            bytes: msg.len() - r.pos,
        });
    }
    Ok(v)
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    items: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], MsgpackError> {
        let left = self.buf.len() - self.pos;
        if n > left {
            return Err(MsgpackError::Truncated {
                at: self.pos,
                needed: n - left,
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn be(&mut self, n: usize) -> Result<u64, MsgpackError> {
        Ok(self
            .take(n)?
            .iter()
            .fold(0u64, |acc, &b| (acc << 8) | b as u64))
    }

    fn value(&mut self, depth: usize) -> Result<Value<'a>, MsgpackError> {
        if depth >= MAX_DEPTH {
            return Err(MsgpackError::TooDeep);
        }
        self.items += 1;
        if self.items > MAX_ITEMS {
            return Err(MsgpackError::TooManyItems);
        }
        let at = self.pos;
        let m = Marker::from_u8(self.take(1)?[0]);
        Ok(match m {
            Marker::Null => Value::Nil,
            Marker::True => Value::Bool(true),
            Marker::False => Value::Bool(false),
            Marker::FixPos(v) => Value::UInt(v as u64),
            Marker::FixNeg(v) => Value::Int(v as i64),
            Marker::U8 => Value::UInt(self.be(1)?),
            Marker::U16 => Value::UInt(self.be(2)?),
            Marker::U32 => Value::UInt(self.be(4)?),
            Marker::U64 => Value::UInt(self.be(8)?),
            Marker::I8 => Value::Int(self.be(1)? as u8 as i8 as i64),
            Marker::I16 => Value::Int(self.be(2)? as u16 as i16 as i64),
            Marker::I32 => Value::Int(self.be(4)? as u32 as i32 as i64),
            Marker::I64 => Value::Int(self.be(8)? as i64),
            Marker::F32 => Value::Float(f32::from_bits(self.be(4)? as u32) as f64),
            Marker::F64 => Value::Float(f64::from_bits(self.be(8)?)),
            Marker::FixStr(n) => self.str(n as usize, at)?,
            Marker::Str8 => self.str_len(1, at)?,
            Marker::Str16 => self.str_len(2, at)?,
            Marker::Str32 => self.str_len(4, at)?,
            Marker::Bin8 => self.bin_len(1)?,
            Marker::Bin16 => self.bin_len(2)?,
            Marker::Bin32 => self.bin_len(4)?,
            Marker::FixArray(n) => self.array(n as usize, depth)?,
            Marker::Array16 => {
                let n = self.be(2)? as usize;
                self.array(n, depth)?
            }
            Marker::Array32 => {
                let n = self.be(4)? as usize;
                self.array(n, depth)?
            }
            Marker::FixMap(n) => self.map(n as usize, depth)?,
            Marker::Map16 => {
                let n = self.be(2)? as usize;
                self.map(n, depth)?
            }
            Marker::Map32 => {
                let n = self.be(4)? as usize;
                self.map(n, depth)?
            }
            Marker::FixExt1
            | Marker::FixExt2
            | Marker::FixExt4
            | Marker::FixExt8
            | Marker::FixExt16
            | Marker::Ext8
            | Marker::Ext16
            | Marker::Ext32 => {
                return Err(MsgpackError::Invalid {
                    at,
                    message: "msgpack extension types are not part of the protocol".into(),
                })
            }
            Marker::Reserved => {
                return Err(MsgpackError::Invalid {
                    at,
                    message: "0xc1 is not a msgpack marker".into(),
                })
            }
        })
    }

    fn str(&mut self, n: usize, at: usize) -> Result<Value<'a>, MsgpackError> {
        let b = self.take(n)?;
        std::str::from_utf8(b)
            .map(Value::Str)
            .map_err(|e| MsgpackError::Invalid {
                at,
                message: format!("string is not UTF-8: {e}"),
            })
    }

    fn str_len(&mut self, w: usize, at: usize) -> Result<Value<'a>, MsgpackError> {
        let n = self.be(w)? as usize;
        self.str(n, at)
    }

    fn bin_len(&mut self, w: usize) -> Result<Value<'a>, MsgpackError> {
        let n = self.be(w)? as usize;
        Ok(Value::Bin(self.take(n)?))
    }

    /// Elements are pushed as they are read, so a claimed length costs nothing until the
    /// elements are there (and [`MAX_ITEMS`] stops it).
    fn array(&mut self, n: usize, depth: usize) -> Result<Value<'a>, MsgpackError> {
        let mut v = Vec::new();
        for _ in 0..n {
            v.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(v))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value<'a>, MsgpackError> {
        let mut v = Vec::new();
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            let x = self.value(depth + 1)?;
            v.push((k, x));
        }
        Ok(Value::Map(v))
    }
}

/// Writing replies: rmp's writers into a `Vec<u8>`, which cannot fail.
pub struct Writer {
    pub buf: Vec<u8>,
}

impl Default for Writer {
    fn default() -> Self {
        Self::new()
    }
}

impl Writer {
    pub fn new() -> Self {
        Self { buf: Vec::new() }
    }

    pub fn map_len(&mut self, n: usize) {
        rmp::encode::write_map_len(&mut self.buf, n as u32).expect("Vec write");
    }

    pub fn str(&mut self, s: &str) {
        rmp::encode::write_str(&mut self.buf, s).expect("Vec write");
    }

    pub fn f64(&mut self, v: f64) {
        rmp::encode::write_f64(&mut self.buf, v).expect("Vec write");
    }

    /// A JSON value as msgpack (metadata): objects as maps with str keys.
    pub fn json(&mut self, v: &serde_json::Value) {
        use serde_json::Value as J;
        let b = &mut self.buf;
        match v {
            J::Null => rmp::encode::write_nil(b).expect("Vec write"),
            J::Bool(x) => rmp::encode::write_bool(b, *x).expect("Vec write"),
            J::Number(n) => {
                if let Some(u) = n.as_u64() {
                    rmp::encode::write_uint(b, u).expect("Vec write");
                } else if let Some(i) = n.as_i64() {
                    rmp::encode::write_sint(b, i).expect("Vec write");
                } else {
                    rmp::encode::write_f64(b, n.as_f64().unwrap_or(f64::NAN)).expect("Vec write");
                }
            }
            J::String(s) => self.str(s),
            J::Array(a) => {
                rmp::encode::write_array_len(b, a.len() as u32).expect("Vec write");
                for x in a {
                    self.json(x);
                }
            }
            J::Object(o) => {
                self.map_len(o.len());
                for (k, x) in o {
                    self.str(k);
                    self.json(x);
                }
            }
        }
    }

    /// An array as `msgpack_numpy` writes one (`dtype` a numpy `dtype.str`, `data` its
    /// row-major bytes), bin keys included: openpi's `unpack_array` looks the fields up as
    /// `bytes`.
    pub fn ndarray(&mut self, shape: &[usize], dtype: &str, data: &[u8]) {
        let b = &mut self.buf;
        rmp::encode::write_map_len(b, 4).expect("Vec write");
        rmp::encode::write_bin(b, b"__ndarray__").expect("Vec write");
        rmp::encode::write_bool(b, true).expect("Vec write");
        rmp::encode::write_bin(b, b"data").expect("Vec write");
        rmp::encode::write_bin(b, data).expect("Vec write");
        rmp::encode::write_bin(b, b"dtype").expect("Vec write");
        rmp::encode::write_str(b, dtype).expect("Vec write");
        rmp::encode::write_bin(b, b"shape").expect("Vec write");
        rmp::encode::write_array_len(b, shape.len() as u32).expect("Vec write");
        for &d in shape {
            rmp::encode::write_uint(b, d as u64).expect("Vec write");
        }
    }

    /// A float32 array (little endian, numpy's `"<f4"`).
    pub fn ndarray_f32(&mut self, shape: &[usize], data: &[f32]) {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.ndarray(shape, "<f4", &bytes);
    }

    pub fn bool(&mut self, v: bool) {
        rmp::encode::write_bool(&mut self.buf, v).expect("Vec write");
    }

    pub fn uint(&mut self, v: u64) {
        rmp::encode::write_uint(&mut self.buf, v).expect("Vec write");
    }
}

/// numpy's element types that observations may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F32,
    F64,
}

impl Dtype {
    pub fn size(self) -> usize {
        match self {
            Dtype::Bool | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }
}

/// A numpy `dtype.str`: `(type, big endian)`. `|` (no order, one byte) and `=` (native: the
/// client's, which is little endian on every machine numpy's wheels exist for) read as little.
pub fn parse_dtype(s: &str) -> Result<(Dtype, bool), String> {
    let (order, code) = s.split_at(s.len().min(1));
    let big = match order {
        "<" | "|" | "=" => false,
        ">" => true,
        _ => {
            return Err(format!(
                "dtype {s:?} is not a numpy dtype string like \"<f4\""
            ))
        }
    };
    let t = match code {
        "b1" => Dtype::Bool,
        "u1" => Dtype::U8,
        "i1" => Dtype::I8,
        "u2" => Dtype::U16,
        "i2" => Dtype::I16,
        "u4" => Dtype::U32,
        "i4" => Dtype::I32,
        "u8" => Dtype::U64,
        "i8" => Dtype::I64,
        "f4" => Dtype::F32,
        "f8" => Dtype::F64,
        _ => {
            return Err(format!(
                "dtype {s:?} is not supported (bool, integers, float32 or float64)"
            ))
        }
    };
    Ok((t, big))
}

/// A numpy array of a message, its bytes borrowed.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray<'a> {
    pub dtype: Dtype,
    pub big_endian: bool,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

impl<'a> NdArray<'a> {
    /// An `__ndarray__` map (or an `__npgeneric__` scalar, shape `[]`). `Err` says what is
    /// wrong with it; `Ok(None)` if `v` is not an encoded array at all.
    pub fn from_value(v: &Value<'a>) -> Result<Option<Self>, String> {
        let Value::Map(_) = v else { return Ok(None) };
        if v.get("__npgeneric__").is_some() {
            return Err("numpy scalars are not observations: send an array".into());
        }
        if v.get("__ndarray__").is_none() {
            return Ok(None);
        }
        let dtype = match v.get("dtype") {
            Some(Value::Str(s)) => *s,
            Some(Value::Bin(b)) => std::str::from_utf8(b).map_err(|_| "dtype is not text")?,
            _ => return Err("array without a dtype string".into()),
        };
        let (dtype, big_endian) = parse_dtype(dtype)?;
        let shape = match v.get("shape") {
            Some(Value::Array(a)) => a
                .iter()
                .map(|d| match d {
                    Value::UInt(n) => {
                        usize::try_from(*n).map_err(|_| "shape too large".to_string())
                    }
                    other => Err(format!("shape holds {}, not sizes", other.kind())),
                })
                .collect::<Result<Vec<_>, _>>()?,
            _ => return Err("array without a shape".into()),
        };
        let data = match v.get("data") {
            Some(Value::Bin(b)) => *b,
            _ => return Err("array without its data bytes".into()),
        };
        let want = shape
            .iter()
            .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d))
            .ok_or("shape overflows")?;
        if want != data.len() {
            return Err(format!(
                "shape {shape:?} of {dtype:?} needs {want} bytes, the data has {}",
                data.len()
            ));
        }
        Ok(Some(Self {
            dtype,
            big_endian,
            shape,
            data,
        }))
    }

    /// Every element as f64 (row-major).
    pub fn to_f64(&self) -> Vec<f64> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|c| {
                let mut b = [0u8; 8];
                if self.big_endian {
                    for (i, &x) in c.iter().rev().enumerate() {
                        b[i] = x;
                    }
                } else {
                    b[..n].copy_from_slice(c);
                }
                let u = u64::from_le_bytes(b);
                match self.dtype {
                    Dtype::Bool => (u != 0) as u8 as f64,
                    Dtype::U8 | Dtype::U16 | Dtype::U32 | Dtype::U64 => u as f64,
                    Dtype::I8 => u as u8 as i8 as f64,
                    Dtype::I16 => u as u16 as i16 as f64,
                    Dtype::I32 => u as u32 as i32 as f64,
                    Dtype::I64 => u as i64 as f64,
                    Dtype::F32 => f32::from_bits(u as u32) as f64,
                    Dtype::F64 => f64::from_bits(u),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `msgpack_numpy.packb({"observation/state": np.array([1.5, -2], np.float32), "prompt":
    /// "open", "reset": True})` with msgpack 1.2.4 (openpi-client 0.1.2's packer), byte for byte.
    const OPENPI: &[u8] = b"\x83\xb1observation/state\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\
\xc4\x08\x00\x00\xc0?\x00\x00\x00\xc0\xc4\x05dtype\xa3<f4\xc4\x05shape\x91\x02\
\xa6prompt\xa4open\xa5reset\xc3";

    #[test]
    fn reads_what_openpi_packs() {
        let v = decode(OPENPI).unwrap();
        let a = NdArray::from_value(v.get("observation/state").unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(a.shape, vec![2]);
        assert_eq!(a.dtype, Dtype::F32);
        assert_eq!(a.to_f64(), vec![1.5, -2.0]);
        assert_eq!(v.get("prompt"), Some(&Value::Str("open")));
        assert_eq!(v.get("reset"), Some(&Value::Bool(true)));
    }

    #[test]
    fn writes_an_array_as_openpi_packs_it() {
        // msgpack_numpy.packb(np.array([1.5, -2], np.float32)), byte for byte.
        let mut w = Writer::new();
        w.ndarray_f32(&[2], &[1.5, -2.0]);
        assert_eq!(
            w.buf,
            b"\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\xc4\x08\x00\x00\xc0?\x00\x00\x00\xc0\
\xc4\x05dtype\xa3<f4\xc4\x05shape\x91\x02"
        );
    }

    #[test]
    fn every_truncation_is_an_error_not_a_panic() {
        for n in 0..OPENPI.len() {
            assert!(decode(&OPENPI[..n]).is_err(), "{n} bytes decoded");
        }
        let mut long = OPENPI.to_vec();
        long.push(0);
        assert_eq!(decode(&long), Err(MsgpackError::Trailing { bytes: 1 }));
    }

    #[test]
    fn claimed_lengths_and_nesting_are_bounded() {
        // An array32 claiming 4 billion elements, with a few present: truncated, no allocation.
        let msg = [0xdd, 0xff, 0xff, 0xff, 0xff, 0xc0, 0xc0];
        assert!(matches!(decode(&msg), Err(MsgpackError::Truncated { .. })));
        // A bin32 claiming 4 GB.
        let msg = [0xc6, 0xff, 0xff, 0xff, 0xff, 1, 2];
        assert!(matches!(decode(&msg), Err(MsgpackError::Truncated { .. })));
        // 10 000 nils in one array: refused at MAX_ITEMS.
        let mut msg = vec![0xdd, 0, 0, 0x27, 0x10];
        msg.extend(std::iter::repeat_n(0xc0, 10_000));
        assert_eq!(decode(&msg), Err(MsgpackError::TooManyItems));
        // Arrays nested 100 deep.
        let msg = vec![0x91; 100];
        assert_eq!(decode(&msg), Err(MsgpackError::TooDeep));
        // Extension types and the reserved marker.
        assert!(matches!(
            decode(&[0xd4, 1, 2]),
            Err(MsgpackError::Invalid { .. })
        ));
        assert!(matches!(decode(&[0xc1]), Err(MsgpackError::Invalid { .. })));
    }

    #[test]
    fn arrays_must_be_consistent() {
        let arr = |dtype: &'static str, shape: Vec<Value<'static>>, data: &'static [u8]| {
            Value::Map(vec![
                (Value::Bin(b"__ndarray__"), Value::Bool(true)),
                (Value::Bin(b"data"), Value::Bin(data)),
                (Value::Bin(b"dtype"), Value::Str(dtype)),
                (Value::Bin(b"shape"), Value::Array(shape)),
            ])
        };
        let e = NdArray::from_value(&arr("<f4", vec![Value::UInt(3)], &[0; 8])).unwrap_err();
        assert!(e.contains("needs 12 bytes"), "{e}");
        let e = NdArray::from_value(&arr("|O", vec![Value::UInt(1)], &[0; 8])).unwrap_err();
        assert!(e.contains("not supported"), "{e}");
        let e = NdArray::from_value(&arr(
            "|u1",
            vec![Value::UInt(u64::MAX), Value::UInt(u64::MAX)],
            &[],
        ))
        .unwrap_err();
        assert!(e.contains("overflow") || e.contains("too large"), "{e}");
        let big = NdArray::from_value(&arr(">i2", vec![Value::UInt(2)], &[0xff, 0xfe, 0, 7]))
            .unwrap()
            .unwrap();
        assert_eq!(big.to_f64(), vec![-2.0, 7.0]);
        assert_eq!(NdArray::from_value(&Value::Map(vec![])), Ok(None));
    }
}
