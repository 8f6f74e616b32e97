//! A minimal reader of ONNX model files: the graph's nodes, initializers, inputs and outputs, with
//! the tensor data borrowed from the file's bytes.
//!
//! ONNX is a protobuf message (`onnx/onnx.proto`, fields cited below). We decode the few fields an
//! importer needs by hand (~200 lines) rather than through `candle-onnx`: that crate pulls prost
//! and a protoc build step, minutes of compile time on this project's two-core machines for a
//! file we read once. Unknown fields are skipped, as protobuf requires. Tensors stored outside the
//! file (`data_location = EXTERNAL`) are refused: our importer wants one self-contained file.

use std::collections::HashMap;

#[derive(Debug, thiserror::Error)]
#[error("not a valid ONNX file: {0}")]
pub struct OnnxError(pub String);

type R<T> = std::result::Result<T, OnnxError>;

/// One decoded protobuf field: its number and its value.
enum Value<'a> {
    Varint(u64),
    /// 64-bit fields (doubles): no field we read has this type, so the value is skipped.
    Fixed64,
    Bytes(&'a [u8]),
    Fixed32(u32),
}

/// Iterate over the fields of one protobuf message.
struct Fields<'a> {
    buf: &'a [u8],
    at: usize,
}

fn varint(buf: &[u8], at: &mut usize) -> R<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *buf
            .get(*at)
            .ok_or_else(|| OnnxError("truncated varint".into()))?;
        *at += 1;
        v |= ((b & 0x7f) as u64) << shift;
        if b & 0x80 == 0 {
            return Ok(v);
        }
    }
    Err(OnnxError("varint longer than 10 bytes".into()))
}

impl<'a> Fields<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Self { buf, at: 0 }
    }
}

impl<'a> Iterator for Fields<'a> {
    type Item = R<(u32, Value<'a>)>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.at >= self.buf.len() {
            return None;
        }
        Some((|| {
            let key = varint(self.buf, &mut self.at)?;
            let field = (key >> 3) as u32;
            let take = |at: &mut usize, n: usize| -> R<&'a [u8]> {
                let s = self
                    .buf
                    .get(*at..*at + n)
                    .ok_or_else(|| OnnxError(format!("field {field} runs past its message")))?;
                *at += n;
                Ok(s)
            };
            let v = match key & 7 {
                0 => Value::Varint(varint(self.buf, &mut self.at)?),
                1 => {
                    take(&mut self.at, 8)?;
                    Value::Fixed64
                }
                2 => {
                    let n = varint(self.buf, &mut self.at)? as usize;
                    Value::Bytes(take(&mut self.at, n)?)
                }
                5 => {
                    let s = take(&mut self.at, 4)?;
                    Value::Fixed32(u32::from_le_bytes(s.try_into().expect("4 bytes")))
                }
                w => return Err(OnnxError(format!("field {field}: unknown wire type {w}"))),
            };
            Ok((field, v))
        })())
    }
}

fn string(v: &Value) -> R<String> {
    match v {
        Value::Bytes(b) => std::str::from_utf8(b)
            .map(str::to_string)
            .map_err(|_| OnnxError("a name is not UTF-8".into())),
        _ => Err(OnnxError("expected a string field".into())),
    }
}

/// Repeated int64: packed (one length-delimited run) or one varint per field.
fn push_ints(v: &Value, out: &mut Vec<i64>) -> R<()> {
    match v {
        Value::Varint(x) => out.push(*x as i64),
        Value::Bytes(b) => {
            let mut at = 0;
            while at < b.len() {
                out.push(varint(b, &mut at)? as i64);
            }
        }
        _ => return Err(OnnxError("expected int64 values".into())),
    }
    Ok(())
}

/// ONNX `TensorProto.DataType` values we read.
pub const FLOAT: i32 = 1;
pub const INT64: i32 = 7;

/// A `TensorProto` (initializer or constant): dims, type, and its data.
#[derive(Debug, Clone)]
pub struct TensorData<'a> {
    pub name: String,
    pub dims: Vec<i64>,
    pub data_type: i32,
    /// `raw_data` (field 9), little-endian, when the file stores it that way (exporters do).
    pub raw: Option<&'a [u8]>,
    /// `float_data` (field 4), when stored as typed values instead.
    pub floats: Vec<f32>,
    /// `int64_data` (field 7).
    pub ints: Vec<i64>,
}

impl TensorData<'_> {
    fn parse(buf: &[u8]) -> R<TensorData<'_>> {
        let mut t = TensorData {
            name: String::new(),
            dims: Vec::new(),
            data_type: 0,
            raw: None,
            floats: Vec::new(),
            ints: Vec::new(),
        };
        for f in Fields::new(buf) {
            let (n, v) = f?;
            match (n, &v) {
                (1, _) => push_ints(&v, &mut t.dims)?,
                (2, Value::Varint(x)) => t.data_type = *x as i32,
                (4, Value::Fixed32(x)) => t.floats.push(f32::from_bits(*x)),
                (4, Value::Bytes(b)) => t.floats.extend(
                    b.chunks_exact(4)
                        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))),
                ),
                (7, _) => push_ints(&v, &mut t.ints)?,
                (8, _) => t.name = string(&v)?,
                (9, Value::Bytes(b)) => t.raw = Some(b),
                (14, Value::Varint(1)) => {
                    return Err(OnnxError(format!(
                        "tensor `{}` is stored in an external file; only self-contained models are read",
                        t.name
                    )))
                }
                _ => {}
            }
        }
        Ok(t)
    }

    pub fn numel(&self) -> usize {
        self.dims.iter().map(|&d| d.max(0) as usize).product()
    }

    /// The values as f32, checking type and count against the dims.
    pub fn to_f32(&self) -> R<Vec<f32>> {
        if self.data_type != FLOAT {
            return Err(OnnxError(format!(
                "tensor `{}` has ONNX data type {}, expected float (1)",
                self.name, self.data_type
            )));
        }
        let v: Vec<f32> = match self.raw {
            Some(b) => b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
            None => self.floats.clone(),
        };
        if v.len() != self.numel() {
            return Err(OnnxError(format!(
                "tensor `{}`: {} values for dims {:?}",
                self.name,
                v.len(),
                self.dims
            )));
        }
        Ok(v)
    }

    /// The values as i64 (Constant shape operands).
    pub fn to_i64(&self) -> R<Vec<i64>> {
        if self.data_type != INT64 {
            return Err(OnnxError(format!(
                "tensor `{}` has ONNX data type {}, expected int64 (7)",
                self.name, self.data_type
            )));
        }
        Ok(match self.raw {
            Some(b) => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect(),
            None => self.ints.clone(),
        })
    }
}

/// A `NodeProto`: one operator application.
#[derive(Debug, Clone)]
pub struct Node<'a> {
    pub name: String,
    pub op_type: String,
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    /// Attributes holding a tensor (`Constant`'s `value`), by attribute name.
    pub tensors: HashMap<String, TensorData<'a>>,
    /// Attributes holding one float, by name (`cubic_coeff_a`).
    pub floats: HashMap<String, f32>,
    /// Attributes holding one int, by name (`axis`).
    pub ints: HashMap<String, i64>,
    /// Attributes holding one string, by name (`mode`).
    pub strings: HashMap<String, String>,
}

impl Node<'_> {
    fn parse(buf: &[u8]) -> R<Node<'_>> {
        let mut n = Node {
            name: String::new(),
            op_type: String::new(),
            inputs: Vec::new(),
            outputs: Vec::new(),
            tensors: HashMap::new(),
            floats: HashMap::new(),
            ints: HashMap::new(),
            strings: HashMap::new(),
        };
        for f in Fields::new(buf) {
            let (field, v) = f?;
            match field {
                1 => n.inputs.push(string(&v)?),
                2 => n.outputs.push(string(&v)?),
                3 => n.name = string(&v)?,
                4 => n.op_type = string(&v)?,
                5 => {
                    let Value::Bytes(b) = v else {
                        return Err(OnnxError("node attribute is not a message".into()));
                    };
                    // AttributeProto: name 1, f 2, i 3, s 4, t 5.
                    let mut name = String::new();
                    let (mut fl, mut int, mut s, mut t) = (None, None, None, None);
                    for af in Fields::new(b) {
                        let (an, av) = af?;
                        match (an, &av) {
                            (1, _) => name = string(&av)?,
                            (2, Value::Fixed32(x)) => fl = Some(f32::from_bits(*x)),
                            (3, Value::Varint(x)) => int = Some(*x as i64),
                            (4, Value::Bytes(bytes)) => {
                                s = Some(String::from_utf8_lossy(bytes).into_owned())
                            }
                            (5, Value::Bytes(bytes)) => t = Some(TensorData::parse(bytes)?),
                            _ => {}
                        }
                    }
                    if let Some(x) = fl {
                        n.floats.insert(name.clone(), x);
                    }
                    if let Some(x) = int {
                        n.ints.insert(name.clone(), x);
                    }
                    if let Some(x) = s {
                        n.strings.insert(name.clone(), x);
                    }
                    if let Some(x) = t {
                        n.tensors.insert(name, x);
                    }
                }
                _ => {}
            }
        }
        Ok(n)
    }
}

/// The parts of a `GraphProto` an importer reads.
#[derive(Debug, Clone)]
pub struct Graph<'a> {
    pub nodes: Vec<Node<'a>>,
    pub initializers: Vec<TensorData<'a>>,
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
}

/// `ValueInfoProto.name` (field 1).
fn value_info_name(v: &Value) -> R<String> {
    let Value::Bytes(b) = v else {
        return Err(OnnxError("graph input/output is not a message".into()));
    };
    for f in Fields::new(b) {
        let (n, v) = f?;
        if n == 1 {
            return string(&v);
        }
    }
    Ok(String::new())
}

/// Decode the graph of an ONNX `ModelProto` (field 7 = graph; in `GraphProto`: 1 node,
/// 5 initializer, 11 input, 12 output).
pub fn parse(bytes: &[u8]) -> R<Graph<'_>> {
    let mut graph = None;
    for f in Fields::new(bytes) {
        let (n, v) = f?;
        if let (7, Value::Bytes(b)) = (n, v) {
            graph = Some(b);
        }
    }
    let g = graph.ok_or_else(|| OnnxError("no graph in the model".into()))?;
    let mut out = Graph {
        nodes: Vec::new(),
        initializers: Vec::new(),
        inputs: Vec::new(),
        outputs: Vec::new(),
    };
    for f in Fields::new(g) {
        let (n, v) = f?;
        match (n, &v) {
            (1, Value::Bytes(b)) => out.nodes.push(Node::parse(b)?),
            (5, Value::Bytes(b)) => out.initializers.push(TensorData::parse(b)?),
            (11, _) => out.inputs.push(value_info_name(&v)?),
            (12, _) => out.outputs.push(value_info_name(&v)?),
            _ => {}
        }
    }
    if out.nodes.is_empty() {
        return Err(OnnxError("the graph has no nodes".into()));
    }
    Ok(out)
}

/// Protobuf encoding, for tests that build small graphs by hand.
#[cfg(test)]
pub(crate) mod encode {
    fn varint(mut v: u64, out: &mut Vec<u8>) {
        loop {
            let b = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(b);
                return;
            }
            out.push(b | 0x80);
        }
    }

    pub fn bytes(field: u32, data: &[u8], out: &mut Vec<u8>) {
        varint(((field as u64) << 3) | 2, out);
        varint(data.len() as u64, out);
        out.extend_from_slice(data);
    }

    pub fn int(field: u32, v: u64, out: &mut Vec<u8>) {
        varint((field as u64) << 3, out);
        varint(v, out);
    }

    pub fn float(field: u32, v: f32, out: &mut Vec<u8>) {
        varint(((field as u64) << 3) | 5, out);
        out.extend_from_slice(&v.to_le_bytes());
    }

    /// A float `TensorProto` with raw data.
    pub fn tensor(name: &str, dims: &[usize], values: &[f32]) -> Vec<u8> {
        let mut t = Vec::new();
        for &d in dims {
            int(1, d as u64, &mut t);
        }
        int(2, 1, &mut t);
        bytes(8, name.as_bytes(), &mut t);
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        bytes(9, &raw, &mut t);
        t
    }

    /// An int64 `TensorProto` (a Constant's value).
    pub fn int_tensor(values: &[i64]) -> Vec<u8> {
        let mut t = Vec::new();
        int(1, values.len() as u64, &mut t);
        int(2, 7, &mut t);
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        bytes(9, &raw, &mut t);
        t
    }

    /// A `NodeProto`; `attrs` are already-encoded `AttributeProto`s.
    pub fn node(op: &str, inputs: &[&str], outputs: &[&str], attrs: &[Vec<u8>]) -> Vec<u8> {
        let mut n = Vec::new();
        for i in inputs {
            bytes(1, i.as_bytes(), &mut n);
        }
        for o in outputs {
            bytes(2, o.as_bytes(), &mut n);
        }
        bytes(4, op.as_bytes(), &mut n);
        for a in attrs {
            bytes(5, a, &mut n);
        }
        n
    }

    pub fn tensor_attr(name: &str, tensor: &[u8]) -> Vec<u8> {
        let mut a = Vec::new();
        bytes(1, name.as_bytes(), &mut a);
        bytes(5, tensor, &mut a);
        int(20, 4, &mut a);
        a
    }

    /// A `ModelProto` around a graph of `nodes` and `initializers`.
    pub fn model(nodes: &[Vec<u8>], initializers: &[Vec<u8>]) -> Vec<u8> {
        let mut g = Vec::new();
        for n in nodes {
            bytes(1, n, &mut g);
        }
        bytes(2, b"test", &mut g);
        for t in initializers {
            bytes(5, t, &mut g);
        }
        let mut m = Vec::new();
        int(1, 7, &mut m);
        bytes(7, &g, &mut m);
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_nodes_initializers_and_attributes() {
        let mut attr = Vec::new();
        encode::bytes(1, b"cubic_coeff_a", &mut attr);
        encode::float(2, -0.75, &mut attr);
        let m = encode::model(
            &[
                encode::node("MatMul", &["x", "w"], &["y"], &[attr]),
                encode::node(
                    "Constant",
                    &[],
                    &["c"],
                    &[encode::tensor_attr("value", &encode::int_tensor(&[6, 64]))],
                ),
            ],
            &[encode::tensor("w", &[2, 3], &[1., 2., 3., 4., 5., 6.])],
        );
        let g = parse(&m).unwrap();
        assert_eq!(g.nodes.len(), 2);
        assert_eq!(g.nodes[0].op_type, "MatMul");
        assert_eq!(g.nodes[0].inputs, vec!["x", "w"]);
        assert_eq!(g.nodes[0].floats["cubic_coeff_a"], -0.75);
        assert_eq!(g.nodes[1].tensors["value"].to_i64().unwrap(), vec![6, 64]);
        let w = &g.initializers[0];
        assert_eq!((w.name.as_str(), w.dims.clone()), ("w", vec![2, 3]));
        assert_eq!(w.to_f32().unwrap(), vec![1., 2., 3., 4., 5., 6.]);
    }

    #[test]
    fn refuses_garbage_and_truncation() {
        assert!(parse(b"\xff\xff\xff").is_err());
        assert!(parse(b"not an onnx file at all").is_err());
        let m = encode::model(
            &[encode::node("Relu", &["x"], &["y"], &[])],
            &[encode::tensor("w", &[4], &[1., 2., 3., 4.])],
        );
        let e = parse(&m[..m.len() - 3]).unwrap_err().to_string();
        assert!(e.contains("runs past"), "{e}");
    }
}
