//! A minimal protobuf reader for the parts of ONNX's `ModelProto` the importer needs:
//! the graph's nodes (name, op type, inputs, outputs) and its float initializers.

use std::collections::BTreeMap;

/// Wire types of the protobuf encoding.
const WIRE_VARINT: u64 = 0;
const WIRE_FIXED64: u64 = 1;
/// Wire type of length-delimited fields.
pub const WIRE_LEN: u64 = 2;
const WIRE_FIXED32: u64 = 5;

/// `ModelProto.graph`.
pub const MODEL_GRAPH: u64 = 7;
/// `GraphProto` fields.
pub const GRAPH_NODE: u64 = 1;
pub const GRAPH_INITIALIZER: u64 = 5;
/// `NodeProto` fields.
pub const NODE_INPUT: u64 = 1;
pub const NODE_OUTPUT: u64 = 2;
pub const NODE_NAME: u64 = 3;
pub const NODE_OP_TYPE: u64 = 4;
/// `TensorProto` fields.
pub const TENSOR_DIMS: u64 = 1;
pub const TENSOR_DATA_TYPE: u64 = 2;
const TENSOR_FLOAT_DATA: u64 = 4;
pub const TENSOR_NAME: u64 = 8;
pub const TENSOR_RAW_DATA: u64 = 9;
const TENSOR_DATA_LOCATION: u64 = 14;
/// `TensorProto.DataType.FLOAT`.
pub const ONNX_FLOAT: i64 = 1;
/// `TensorProto.DataLocation.EXTERNAL`.
const LOCATION_EXTERNAL: i64 = 1;

/// A decoding failure (byte offset and reason).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("malformed protobuf at byte {offset}: {reason}")]
pub struct ProtoError {
    /// Offset inside the message being decoded.
    pub offset: usize,
    /// What was wrong.
    pub reason: &'static str,
}

/// One field value.
enum Value<'a> {
    Varint(u64),
    Bytes(&'a [u8]),
    Fixed,
}

struct Fields<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Fields<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }

    fn err(&self, reason: &'static str) -> ProtoError {
        ProtoError { offset: self.pos, reason }
    }

    fn varint(&mut self) -> Result<u64, ProtoError> {
        let mut out = 0u64;
        for shift in (0..64).step_by(7) {
            let byte = *self.buf.get(self.pos).ok_or_else(|| self.err("truncated varint"))?;
            self.pos += 1;
            out |= u64::from(byte & 0x7f) << shift;
            if byte & 0x80 == 0 {
                return Ok(out);
            }
        }
        Err(self.err("varint longer than 10 bytes"))
    }

    fn skip(&mut self, n: usize) -> Result<&'a [u8], ProtoError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        let end = end.ok_or_else(|| self.err("field runs past the message"))?;
        let out = &self.buf[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    /// The next (field number, value), or None at the end.
    fn next_field(&mut self) -> Result<Option<(u64, Value<'a>)>, ProtoError> {
        if self.pos >= self.buf.len() {
            return Ok(None);
        }
        let key = self.varint()?;
        let value = match key & 7 {
            WIRE_VARINT => Value::Varint(self.varint()?),
            WIRE_FIXED64 => {
                self.skip(8)?;
                Value::Fixed
            }
            WIRE_LEN => {
                let n = usize::try_from(self.varint()?).map_err(|_| self.err("length overflow"))?;
                Value::Bytes(self.skip(n)?)
            }
            WIRE_FIXED32 => {
                self.skip(4)?;
                Value::Fixed
            }
            _ => return Err(self.err("unsupported wire type")),
        };
        Ok(Some((key >> 3, value)))
    }
}

fn string(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// A graph node.
#[derive(Debug, Clone, Default)]
pub struct OnnxNode {
    /// Node name (e.g. `/backbone/encoder/layer.0/attention/attention/query/MatMul`).
    pub name: String,
    /// Operator.
    pub op_type: String,
    /// Input value names.
    pub inputs: Vec<String>,
    /// Output value names.
    pub outputs: Vec<String>,
}

/// A float initializer.
#[derive(Debug, Clone, Default)]
pub struct OnnxTensor {
    /// Initializer name.
    pub name: String,
    /// Dims.
    pub dims: Vec<usize>,
    /// ONNX data type code.
    pub data_type: i64,
    /// Values (only for float tensors with inline data).
    pub data: Vec<f32>,
}

/// The graph's nodes and initializers.
#[derive(Debug, Clone, Default)]
pub struct OnnxGraph {
    /// Nodes in graph order.
    pub nodes: Vec<OnnxNode>,
    /// Initializers by name.
    pub initializers: BTreeMap<String, OnnxTensor>,
}

fn parse_node(buf: &[u8]) -> Result<OnnxNode, ProtoError> {
    let mut node = OnnxNode::default();
    let mut f = Fields::new(buf);
    while let Some((field, value)) = f.next_field()? {
        if let Value::Bytes(b) = value {
            match field {
                NODE_INPUT => node.inputs.push(string(b)),
                NODE_OUTPUT => node.outputs.push(string(b)),
                NODE_NAME => node.name = string(b),
                NODE_OP_TYPE => node.op_type = string(b),
                _ => {}
            }
        }
    }
    Ok(node)
}

fn floats(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

fn parse_tensor(buf: &[u8]) -> Result<OnnxTensor, ProtoError> {
    let mut t = OnnxTensor::default();
    let mut raw: Option<&[u8]> = None;
    let mut float_data = Vec::new();
    let mut f = Fields::new(buf);
    while let Some((field, value)) = f.next_field()? {
        match (field, value) {
            (TENSOR_DIMS, Value::Varint(v)) => t.dims.push(v as usize),
            (TENSOR_DIMS, Value::Bytes(b)) => {
                let mut packed = Fields::new(b);
                while packed.pos < b.len() {
                    t.dims.push(packed.varint()? as usize);
                }
            }
            (TENSOR_DATA_TYPE, Value::Varint(v)) => t.data_type = v as i64,
            (TENSOR_FLOAT_DATA, Value::Bytes(b)) => float_data.extend(floats(b)),
            (TENSOR_NAME, Value::Bytes(b)) => t.name = string(b),
            (TENSOR_RAW_DATA, Value::Bytes(b)) => raw = Some(b),
            (TENSOR_DATA_LOCATION, Value::Varint(v)) if v as i64 == LOCATION_EXTERNAL => {
                return Err(ProtoError { offset: 0, reason: "external tensor data unsupported" });
            }
            _ => {}
        }
    }
    if t.data_type == ONNX_FLOAT {
        t.data = match raw {
            Some(b) => floats(b),
            None => float_data,
        };
    }
    Ok(t)
}

/// Parses a serialized `ModelProto` and returns its main graph.
pub fn parse_model(bytes: &[u8]) -> Result<OnnxGraph, ProtoError> {
    let mut graph_bytes = None;
    let mut f = Fields::new(bytes);
    while let Some((field, value)) = f.next_field()? {
        if let (MODEL_GRAPH, Value::Bytes(b)) = (field, value) {
            graph_bytes = Some(b);
        }
    }
    let graph_bytes = graph_bytes.ok_or(ProtoError { offset: 0, reason: "no graph" })?;
    let mut graph = OnnxGraph::default();
    let mut g = Fields::new(graph_bytes);
    while let Some((field, value)) = g.next_field()? {
        match (field, value) {
            (GRAPH_NODE, Value::Bytes(b)) => graph.nodes.push(parse_node(b)?),
            (GRAPH_INITIALIZER, Value::Bytes(b)) => {
                let t = parse_tensor(b)?;
                graph.initializers.insert(t.name.clone(), t);
            }
            _ => {}
        }
    }
    Ok(graph)
}

/// Protobuf writing, for hand-built models in tests and fuzz seeds.
pub mod write {
    use super::WIRE_LEN;

    /// Appends `v` as a base-128 varint.
    pub fn varint(mut v: u64, out: &mut Vec<u8>) {
        loop {
            let byte = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(byte);
                return;
            }
            out.push(byte | 0x80);
        }
    }

    /// Appends a length-delimited field.
    pub fn len_field(field: u64, payload: &[u8], out: &mut Vec<u8>) {
        varint(field << 3 | WIRE_LEN, out);
        varint(payload.len() as u64, out);
        out.extend_from_slice(payload);
    }
}

#[cfg(test)]
mod tests {
    use super::write::{len_field, varint};
    use super::*;

    #[test]
    fn parses_a_hand_built_model() {
        let mut tensor = Vec::new();
        varint(TENSOR_DIMS << 3, &mut tensor);
        varint(2, &mut tensor);
        varint(TENSOR_DATA_TYPE << 3, &mut tensor);
        varint(1, &mut tensor);
        len_field(TENSOR_NAME, b"w", &mut tensor);
        let raw: Vec<u8> = [1.5f32, -2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        len_field(TENSOR_RAW_DATA, &raw, &mut tensor);
        let mut node = Vec::new();
        len_field(NODE_INPUT, b"x", &mut node);
        len_field(NODE_INPUT, b"w", &mut node);
        len_field(NODE_OUTPUT, b"y", &mut node);
        len_field(NODE_NAME, b"/a/MatMul", &mut node);
        len_field(NODE_OP_TYPE, b"MatMul", &mut node);
        let mut graph = Vec::new();
        len_field(GRAPH_NODE, &node, &mut graph);
        len_field(GRAPH_INITIALIZER, &tensor, &mut graph);
        let mut model = Vec::new();
        varint(1 << 3, &mut model); // ir_version
        varint(7, &mut model);
        len_field(MODEL_GRAPH, &graph, &mut model);
        let g = parse_model(&model).expect("valid model");
        assert_eq!(g.nodes[0].name, "/a/MatMul");
        assert_eq!(g.nodes[0].inputs, vec!["x", "w"]);
        assert_eq!(g.initializers["w"].data, vec![1.5, -2.0]);
        assert_eq!(g.initializers["w"].dims, vec![2]);
        assert!(parse_model(&model[..model.len() - 3]).is_err());
    }
}
