//! ONNX models: the protobuf messages (the subset of `onnx.proto3` a model file needs, declared
//! with prost's derive so no `protoc` is needed at build time) and a small interpreter for the
//! operators an exported MLP policy uses.
//!
//! The interpreter runs float32 and int64 tensors with numpy broadcasting. Supported
//! operators: Add, Cast, Clip, Concat, Constant, ConstantOfShape, Div, Exp, Expand, Flatten,
//! Gemm, Identity, Log, MatMul, Mul, Neg, Pow, ReduceSum, Relu, Reshape, Shape, Sigmoid, Slice,
//! Sqrt, Sub, Tanh. A model with anything else is refused at load time with the operator named.
//! Matrix products accumulate in f64.

use std::collections::HashMap;
use std::path::Path;

use prost::Message;

/// Why a model cannot be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    /// The file cannot be read.
    #[error("cannot read ONNX model `{path}`: {source}")]
    Read {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The bytes are not an ONNX protobuf.
    #[error("`{path}` is not an ONNX model: {message}")]
    Decode {
        /// The file.
        path: String,
        /// The decoder's message.
        message: String,
    },
    /// The model uses something the interpreter does not run.
    #[error("ONNX model `{path}`: {message}")]
    Unsupported {
        /// The file.
        path: String,
        /// What.
        message: String,
    },
    /// Running the graph failed (bad input shape, a malformed node).
    #[error("ONNX node `{node}` ({op}): {message}")]
    Run {
        /// Node name or first output.
        node: String,
        /// Operator.
        op: String,
        /// What went wrong.
        message: String,
    },
}

/// The protobuf messages (field numbers from `onnx/onnx.proto3`).
pub mod proto {
    /// `ModelProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        /// IR version.
        #[prost(int64, tag = "1")]
        pub ir_version: i64,
        /// Producer.
        #[prost(string, tag = "2")]
        pub producer_name: String,
        /// The graph.
        #[prost(message, optional, tag = "7")]
        pub graph: Option<GraphProto>,
        /// Operator sets.
        #[prost(message, repeated, tag = "8")]
        pub opset_import: Vec<OperatorSetIdProto>,
        /// Producer version.
        #[prost(string, tag = "3")]
        pub producer_version: String,
        /// Documentation.
        #[prost(string, tag = "6")]
        pub doc_string: String,
        /// Named metadata (`roverfly.*` keys for models this project exports).
        #[prost(message, repeated, tag = "14")]
        pub metadata_props: Vec<StringStringEntryProto>,
    }

    /// `StringStringEntryProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct StringStringEntryProto {
        /// Key.
        #[prost(string, tag = "1")]
        pub key: String,
        /// Value.
        #[prost(string, tag = "2")]
        pub value: String,
    }

    /// `OperatorSetIdProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OperatorSetIdProto {
        /// Domain ("" is the default ONNX domain).
        #[prost(string, tag = "1")]
        pub domain: String,
        /// Version.
        #[prost(int64, tag = "2")]
        pub version: i64,
    }

    /// `GraphProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct GraphProto {
        /// Nodes, topologically sorted.
        #[prost(message, repeated, tag = "1")]
        pub node: Vec<NodeProto>,
        /// Name.
        #[prost(string, tag = "2")]
        pub name: String,
        /// Constant tensors.
        #[prost(message, repeated, tag = "5")]
        pub initializer: Vec<TensorProto>,
        /// Graph inputs.
        #[prost(message, repeated, tag = "11")]
        pub input: Vec<ValueInfoProto>,
        /// Graph outputs.
        #[prost(message, repeated, tag = "12")]
        pub output: Vec<ValueInfoProto>,
    }

    /// `NodeProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct NodeProto {
        /// Input value names.
        #[prost(string, repeated, tag = "1")]
        pub input: Vec<String>,
        /// Output value names.
        #[prost(string, repeated, tag = "2")]
        pub output: Vec<String>,
        /// Name.
        #[prost(string, tag = "3")]
        pub name: String,
        /// Operator.
        #[prost(string, tag = "4")]
        pub op_type: String,
        /// Attributes.
        #[prost(message, repeated, tag = "5")]
        pub attribute: Vec<AttributeProto>,
        /// Domain.
        #[prost(string, tag = "7")]
        pub domain: String,
    }

    /// `AttributeProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct AttributeProto {
        /// Name.
        #[prost(string, tag = "1")]
        pub name: String,
        /// Float value.
        #[prost(float, tag = "2")]
        pub f: f32,
        /// Int value.
        #[prost(int64, tag = "3")]
        pub i: i64,
        /// Bytes value.
        #[prost(bytes = "vec", tag = "4")]
        pub s: Vec<u8>,
        /// Tensor value.
        #[prost(message, optional, tag = "5")]
        pub t: Option<TensorProto>,
        /// Floats.
        #[prost(float, repeated, tag = "7")]
        pub floats: Vec<f32>,
        /// Ints.
        #[prost(int64, repeated, tag = "8")]
        pub ints: Vec<i64>,
        /// `AttributeType`.
        #[prost(int32, tag = "20")]
        pub r#type: i32,
    }

    /// `TensorProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorProto {
        /// Shape.
        #[prost(int64, repeated, tag = "1")]
        pub dims: Vec<i64>,
        /// `DataType` (1 float, 7 int64, 11 double, 6 int32).
        #[prost(int32, tag = "2")]
        pub data_type: i32,
        /// Float data (when not raw).
        #[prost(float, repeated, tag = "4")]
        pub float_data: Vec<f32>,
        /// Int32 data.
        #[prost(int32, repeated, tag = "5")]
        pub int32_data: Vec<i32>,
        /// Int64 data.
        #[prost(int64, repeated, tag = "7")]
        pub int64_data: Vec<i64>,
        /// Name.
        #[prost(string, tag = "8")]
        pub name: String,
        /// Little-endian raw data.
        #[prost(bytes = "vec", tag = "9")]
        pub raw_data: Vec<u8>,
        /// Double data.
        #[prost(double, repeated, tag = "10")]
        pub double_data: Vec<f64>,
        /// Where the data lives (1 = external, unsupported).
        #[prost(int32, tag = "14")]
        pub data_location: i32,
    }

    /// `ValueInfoProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ValueInfoProto {
        /// Name.
        #[prost(string, tag = "1")]
        pub name: String,
        /// Type.
        #[prost(message, optional, tag = "2")]
        pub r#type: Option<TypeProto>,
    }

    /// `TypeProto` (tensors only).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TypeProto {
        /// Tensor type.
        #[prost(message, optional, tag = "1")]
        pub tensor_type: Option<TensorTypeProto>,
    }

    /// `TypeProto.Tensor`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorTypeProto {
        /// Element type.
        #[prost(int32, tag = "1")]
        pub elem_type: i32,
        /// Shape.
        #[prost(message, optional, tag = "2")]
        pub shape: Option<TensorShapeProto>,
    }

    /// `TensorShapeProto`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShapeProto {
        /// Dimensions.
        #[prost(message, repeated, tag = "1")]
        pub dim: Vec<Dimension>,
    }

    /// `TensorShapeProto.Dimension` (a oneof of value and symbolic name).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Dimension {
        /// Fixed size.
        #[prost(int64, optional, tag = "1")]
        pub dim_value: Option<i64>,
        /// Symbolic size.
        #[prost(string, optional, tag = "2")]
        pub dim_param: Option<String>,
    }
}

/// Tensor data: float32 or int64 (shapes, axes and indices).
#[derive(Debug, Clone, PartialEq)]
pub enum Data {
    /// Float32 values.
    F32(Vec<f32>),
    /// Int64 values.
    I64(Vec<i64>),
}

/// A dense row-major tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: Data,
}

impl Tensor {
    /// A float tensor.
    pub fn f32(shape: Vec<usize>, v: Vec<f32>) -> Self {
        Self {
            shape,
            data: Data::F32(v),
        }
    }

    fn i64(shape: Vec<usize>, v: Vec<i64>) -> Self {
        Self {
            shape,
            data: Data::I64(v),
        }
    }

    /// The float values, if float.
    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            Data::F32(v) => Some(v),
            Data::I64(_) => None,
        }
    }

    fn to_f64(&self) -> Vec<f64> {
        match &self.data {
            Data::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Data::I64(v) => v.iter().map(|&x| x as f64).collect(),
        }
    }

    fn ints(&self) -> Result<Vec<i64>, String> {
        match &self.data {
            Data::I64(v) => Ok(v.clone()),
            Data::F32(_) => Err("expected an int64 tensor".to_owned()),
        }
    }
}

/// Most elements one tensor may hold (1 GiB of float32): larger shapes are refused.
pub const MAX_ELEMENTS: usize = 1 << 28;

/// The element count of `shape`, refusing overflow and anything over [`MAX_ELEMENTS`].
fn elements(shape: &[usize]) -> Result<usize, String> {
    shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .filter(|&n| n <= MAX_ELEMENTS)
        .ok_or_else(|| format!("shape {shape:?} is larger than {MAX_ELEMENTS} elements"))
}

/// Dimensions from an int64 shape tensor, refusing negatives and oversized shapes.
fn dims_of(t: &Tensor) -> Result<Vec<usize>, String> {
    let shape: Vec<usize> = t
        .ints()?
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("dimension {d}")))
        .collect::<Result<_, _>>()?;
    elements(&shape)?;
    Ok(shape)
}

fn tensor_from_proto(t: &proto::TensorProto) -> Result<Tensor, String> {
    if t.data_location == 1 {
        return Err(format!("tensor `{}` has external data", t.name));
    }
    let shape: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("tensor `{}` dim {d}", t.name)))
        .collect::<Result<_, _>>()?;
    let n = elements(&shape).map_err(|e| format!("tensor `{}`: {e}", t.name))?;
    let raw = &t.raw_data;
    let out = match t.data_type {
        1 => {
            let v: Vec<f32> = if !raw.is_empty() {
                raw.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect()
            } else {
                t.float_data.clone()
            };
            Tensor::f32(shape, v)
        }
        11 => {
            let v: Vec<f32> = if !raw.is_empty() {
                raw.chunks_exact(8)
                    .map(|c| {
                        let mut b = [0u8; 8];
                        b.copy_from_slice(c);
                        f64::from_le_bytes(b) as f32
                    })
                    .collect()
            } else {
                t.double_data.iter().map(|&x| x as f32).collect()
            };
            Tensor::f32(shape, v)
        }
        7 => {
            let v: Vec<i64> = if !raw.is_empty() {
                raw.chunks_exact(8)
                    .map(|c| {
                        let mut b = [0u8; 8];
                        b.copy_from_slice(c);
                        i64::from_le_bytes(b)
                    })
                    .collect()
            } else {
                t.int64_data.clone()
            };
            Tensor::i64(shape, v)
        }
        6 => {
            let v: Vec<i64> = if !raw.is_empty() {
                raw.chunks_exact(4)
                    .map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                    .collect()
            } else {
                t.int32_data.iter().map(|&x| i64::from(x)).collect()
            };
            Tensor::i64(shape, v)
        }
        other => return Err(format!("tensor `{}` has data type {other}", t.name)),
    };
    let got = match &out.data {
        Data::F32(v) => v.len(),
        Data::I64(v) => v.len(),
    };
    if got != n {
        return Err(format!(
            "tensor `{}`: {got} values for shape {:?}",
            t.name, out.shape
        ));
    }
    Ok(out)
}

const SUPPORTED: [&str; 26] = [
    "Add",
    "Cast",
    "Clip",
    "Concat",
    "Constant",
    "ConstantOfShape",
    "Div",
    "Exp",
    "Expand",
    "Flatten",
    "Gemm",
    "Identity",
    "Log",
    "MatMul",
    "Mul",
    "Neg",
    "Pow",
    "ReduceSum",
    "Relu",
    "Reshape",
    "Shape",
    "Sigmoid",
    "Slice",
    "Sqrt",
    "Sub",
    "Tanh",
];

/// A loaded model: initialisers decoded, nodes checked.
#[derive(Debug, Clone)]
pub struct OnnxModel {
    path: String,
    nodes: Vec<proto::NodeProto>,
    init: HashMap<String, Tensor>,
    /// Graph input names and their static shapes (`None` for symbolic dimensions).
    pub inputs: Vec<(String, Vec<Option<usize>>)>,
    /// Graph output names.
    pub outputs: Vec<String>,
    /// Producer and default opset, for the report.
    pub producer: String,
    /// Default-domain opset version.
    pub opset: i64,
    /// The model's metadata properties, in file order.
    pub metadata: Vec<(String, String)>,
}

impl OnnxModel {
    /// Reads and checks a model file.
    pub fn load(path: &Path) -> Result<Self, OnnxError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| OnnxError::Read {
            path: p.clone(),
            source,
        })?;
        Self::from_bytes(&bytes, &p)
    }

    /// Decodes and checks a model (`name` is used in messages).
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self, OnnxError> {
        let decode = |message: String| OnnxError::Decode {
            path: name.to_owned(),
            message,
        };
        let unsupported = |message: String| OnnxError::Unsupported {
            path: name.to_owned(),
            message,
        };
        let m = proto::ModelProto::decode(bytes).map_err(|e| decode(e.to_string()))?;
        let g = m
            .graph
            .ok_or_else(|| decode("the model has no graph".to_owned()))?;
        if g.node.is_empty() || g.output.is_empty() {
            return Err(decode("the graph has no nodes or no outputs".to_owned()));
        }
        for n in &g.node {
            if !(n.domain.is_empty() || n.domain == "ai.onnx") {
                return Err(unsupported(format!(
                    "operator domain `{}` (node `{}`)",
                    n.domain, n.name
                )));
            }
            if !SUPPORTED.contains(&n.op_type.as_str()) {
                return Err(unsupported(format!(
                    "operator `{}` (node `{}`) is not supported; supported: {}",
                    n.op_type,
                    n.name,
                    SUPPORTED.join(", ")
                )));
            }
        }
        let mut init = HashMap::new();
        for t in &g.initializer {
            init.insert(
                t.name.clone(),
                tensor_from_proto(t).map_err(|e| decode(e.clone()))?,
            );
        }
        let inputs = g
            .input
            .iter()
            .filter(|i| !init.contains_key(&i.name))
            .map(|i| {
                let dims = i
                    .r#type
                    .as_ref()
                    .and_then(|t| t.tensor_type.as_ref())
                    .and_then(|t| t.shape.as_ref())
                    .map(|s| {
                        s.dim
                            .iter()
                            .map(|d| d.dim_value.and_then(|v| usize::try_from(v).ok()))
                            .collect()
                    })
                    .unwrap_or_default();
                (i.name.clone(), dims)
            })
            .collect();
        let opset = m
            .opset_import
            .iter()
            .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
            .map_or(0, |o| o.version);
        Ok(Self {
            path: name.to_owned(),
            nodes: g.node,
            init,
            inputs,
            outputs: g.output.iter().map(|o| o.name.clone()).collect(),
            producer: m.producer_name,
            opset,
            metadata: m
                .metadata_props
                .into_iter()
                .map(|e| (e.key, e.value))
                .collect(),
        })
    }

    /// The model's name in messages (its path).
    pub fn name(&self) -> &str {
        &self.path
    }

    /// The metadata value under `key`, if the model has one.
    pub fn metadata_value(&self, key: &str) -> Option<&str> {
        self.metadata
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    /// An initialiser by name.
    pub fn initializer(&self, name: &str) -> Option<&Tensor> {
        self.init.get(name)
    }

    /// Runs the graph on `inputs` and returns the graph outputs, in order.
    pub fn run(&self, inputs: &[(&str, Tensor)]) -> Result<Vec<Tensor>, OnnxError> {
        let all: Vec<usize> = (0..self.outputs.len()).collect();
        self.run_outputs(inputs, &all)
    }

    /// Runs only the nodes graph outputs `wanted` (indices into [`Self::outputs`]) depend
    /// on, and returns those outputs, in `wanted` order.
    pub fn run_outputs(
        &self,
        inputs: &[(&str, Tensor)],
        wanted: &[usize],
    ) -> Result<Vec<Tensor>, OnnxError> {
        let names: Vec<&String> = wanted
            .iter()
            .map(|&i| {
                self.outputs.get(i).ok_or_else(|| OnnxError::Run {
                    node: format!("output {i}"),
                    op: "output".to_owned(),
                    message: format!("the graph has {} outputs", self.outputs.len()),
                })
            })
            .collect::<Result<_, _>>()?;
        // Nodes needed: walk back from the wanted outputs (nodes are topologically sorted).
        let mut needed_vals: std::collections::HashSet<&str> =
            names.iter().map(|s| s.as_str()).collect();
        let mut needed = vec![false; self.nodes.len()];
        for (k, n) in self.nodes.iter().enumerate().rev() {
            if n.output.iter().any(|o| needed_vals.contains(o.as_str())) {
                needed[k] = true;
                needed_vals.extend(n.input.iter().map(String::as_str));
            }
        }
        let mut vals: HashMap<&str, Tensor> = HashMap::new();
        for (name, t) in inputs {
            vals.insert(name, t.clone());
        }
        for n in self
            .nodes
            .iter()
            .zip(&needed)
            .filter(|(_, &k)| k)
            .map(|(n, _)| n)
        {
            let err = |message: String| OnnxError::Run {
                node: if n.name.is_empty() {
                    n.output.first().cloned().unwrap_or_default()
                } else {
                    n.name.clone()
                },
                op: n.op_type.clone(),
                message,
            };
            let mut args = Vec::with_capacity(n.input.len());
            for i in &n.input {
                if i.is_empty() {
                    args.push(None);
                    continue;
                }
                let t = vals
                    .get(i.as_str())
                    .or_else(|| self.init.get(i))
                    .ok_or_else(|| err(format!("input `{i}` is not defined")))?;
                args.push(Some(t));
            }
            let out = eval_node(n, &args).map_err(err)?;
            let name = n
                .output
                .first()
                .ok_or_else(|| err("no output".to_owned()))?;
            vals.insert(name.as_str(), out);
        }
        names
            .iter()
            .map(|o| {
                vals.remove(o.as_str())
                    .or_else(|| self.init.get(o.as_str()).cloned())
                    .ok_or_else(|| OnnxError::Run {
                        node: (*o).clone(),
                        op: "output".to_owned(),
                        message: "graph output never computed".to_owned(),
                    })
            })
            .collect()
    }
}

fn attr<'a>(n: &'a proto::NodeProto, name: &str) -> Option<&'a proto::AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

fn attr_i(n: &proto::NodeProto, name: &str, default: i64) -> i64 {
    attr(n, name).map_or(default, |a| a.i)
}

fn attr_f(n: &proto::NodeProto, name: &str, default: f32) -> f32 {
    attr(n, name).map_or(default, |a| a.f)
}

fn arg<'a>(args: &[Option<&'a Tensor>], i: usize) -> Result<&'a Tensor, String> {
    args.get(i)
        .copied()
        .flatten()
        .ok_or_else(|| format!("missing input {i}"))
}

fn broadcast_shape(a: &[usize], b: &[usize]) -> Result<Vec<usize>, String> {
    let n = a.len().max(b.len());
    let mut out = vec![0; n];
    for (i, o) in out.iter_mut().enumerate() {
        let da = if i + a.len() >= n {
            a[i + a.len() - n]
        } else {
            1
        };
        let db = if i + b.len() >= n {
            b[i + b.len() - n]
        } else {
            1
        };
        *o = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            return Err(format!("shapes {a:?} and {b:?} do not broadcast"));
        };
    }
    Ok(out)
}

/// Index into a tensor of shape `shape` broadcast to `out` for the flat output index `k`.
fn broadcast_index(k: usize, out: &[usize], shape: &[usize]) -> usize {
    let off = out.len() - shape.len();
    let mut rem = k;
    let mut idx = 0;
    let mut stride = 1;
    for d in (0..out.len()).rev() {
        let coord = rem % out[d];
        rem /= out[d];
        if d >= off {
            let s = shape[d - off];
            if s != 1 {
                idx += coord * stride;
            }
            stride *= s;
        }
    }
    idx
}

fn binary(a: &Tensor, b: &Tensor, f: impl Fn(f64, f64) -> f64) -> Result<Tensor, String> {
    let shape = broadcast_shape(&a.shape, &b.shape)?;
    let n = elements(&shape)?;
    match (&a.data, &b.data) {
        (Data::I64(x), Data::I64(y)) => {
            let v = (0..n)
                .map(|k| {
                    let p = x[broadcast_index(k, &shape, &a.shape)] as f64;
                    let q = y[broadcast_index(k, &shape, &b.shape)] as f64;
                    f(p, q) as i64
                })
                .collect();
            Ok(Tensor::i64(shape, v))
        }
        (Data::F32(x), Data::F32(y)) if a.shape == b.shape => Ok(Tensor::f32(
            shape,
            x.iter()
                .zip(y)
                .map(|(&p, &q)| f(f64::from(p), f64::from(q)) as f32)
                .collect(),
        )),
        (Data::F32(x), Data::F32(y)) if y.len() == 1 => {
            let q = f64::from(y[0]);
            Ok(Tensor::f32(
                shape,
                x.iter().map(|&p| f(f64::from(p), q) as f32).collect(),
            ))
        }
        _ => {
            let (x, y) = (a.to_f64(), b.to_f64());
            let v = (0..n)
                .map(|k| {
                    let p = x[broadcast_index(k, &shape, &a.shape)];
                    let q = y[broadcast_index(k, &shape, &b.shape)];
                    f(p, q) as f32
                })
                .collect();
            Ok(Tensor::f32(shape, v))
        }
    }
}

fn unary(a: &Tensor, f: impl Fn(f64) -> f64) -> Result<Tensor, String> {
    match &a.data {
        Data::F32(v) => Ok(Tensor::f32(
            a.shape.clone(),
            v.iter().map(|&x| f(f64::from(x)) as f32).collect(),
        )),
        Data::I64(_) => Err("expected a float tensor".to_owned()),
    }
}

/// A dot product in f64 with four partial sums (so it vectorises).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// `[m, k] x [k, n]` (or transposed) products, accumulated in f64.
fn matmul2(
    a: &[f32],
    (m, k): (usize, usize),
    trans_a: bool,
    b: &[f32],
    n: usize,
    trans_b: bool,
) -> Vec<f64> {
    // Rows of A and columns of B as contiguous vectors, then plain dot products.
    let rows: Vec<f64> = if trans_a {
        (0..m * k)
            .map(|x| f64::from(a[(x % k) * m + x / k]))
            .collect()
    } else {
        a.iter().map(|&x| f64::from(x)).collect()
    };
    let cols: Vec<f64> = if trans_b {
        b.iter().map(|&x| f64::from(x)).collect()
    } else {
        (0..n * k)
            .map(|x| f64::from(b[(x % k) * n + x / k]))
            .collect()
    };
    let mut out = vec![0.0f64; m * n];
    for (i, row) in rows.chunks_exact(k.max(1)).enumerate().take(m) {
        for (j, col) in cols.chunks_exact(k.max(1)).enumerate().take(n) {
            out[i * n + j] = dot(row, col);
        }
    }
    out
}

fn float_of<'a>(t: &'a Tensor, what: &str) -> Result<&'a [f32], String> {
    t.as_f32()
        .ok_or_else(|| format!("{what} must be a float tensor"))
}

fn resolve_shape(spec: &[i64], input: &[usize], allow_zero: bool) -> Result<Vec<usize>, String> {
    let total: usize = input.iter().product();
    let mut out = Vec::with_capacity(spec.len());
    let mut infer = None;
    for (i, &d) in spec.iter().enumerate() {
        match d {
            -1 if infer.is_none() => {
                infer = Some(i);
                out.push(1);
            }
            0 if !allow_zero => out.push(
                *input
                    .get(i)
                    .ok_or_else(|| format!("shape {spec:?}: no input dim {i}"))?,
            ),
            d if d >= 0 => out.push(d as usize),
            _ => return Err(format!("bad shape {spec:?}")),
        }
    }
    elements(&out)?;
    if let Some(i) = infer {
        let rest: usize = out.iter().product();
        if rest == 0 || !total.is_multiple_of(rest) {
            return Err(format!("cannot reshape {input:?} to {spec:?}"));
        }
        out[i] = total / rest;
    }
    if out.iter().product::<usize>() != total {
        return Err(format!("cannot reshape {input:?} to {spec:?}"));
    }
    Ok(out)
}

/// Row-major strides of `shape`.
fn strides(shape: &[usize]) -> Vec<usize> {
    let mut st = vec![1; shape.len()];
    for d in (0..shape.len().saturating_sub(1)).rev() {
        st[d] = st[d + 1] * shape[d + 1];
    }
    st
}

/// Gathers the elements at `index(k)` for every output element `k`, keeping the data type.
fn gather(t: &Tensor, shape: Vec<usize>, index: impl Fn(usize) -> usize) -> Tensor {
    let len = shape.iter().product();
    match &t.data {
        Data::F32(v) => Tensor::f32(shape, (0..len).map(|k| v[index(k)]).collect()),
        Data::I64(v) => Tensor::i64(shape, (0..len).map(|k| v[index(k)]).collect()),
    }
}

/// `Slice` (opset 10+): starts, ends, optional axes and steps as int64 inputs; positive steps.
fn slice(t: &Tensor, args: &[Option<&Tensor>]) -> Result<Tensor, String> {
    let r = t.shape.len() as i64;
    let starts = arg(args, 1)?.ints()?;
    let ends = arg(args, 2)?.ints()?;
    if starts.len() != ends.len() {
        return Err(format!("{} starts and {} ends", starts.len(), ends.len()));
    }
    let axes = match args.get(3).copied().flatten() {
        Some(a) => a.ints()?,
        None => (0..starts.len() as i64).collect(),
    };
    let steps = match args.get(4).copied().flatten() {
        Some(s) => s.ints()?,
        None => vec![1; starts.len()],
    };
    if axes.len() != starts.len() || steps.len() != starts.len() {
        return Err("starts, ends, axes and steps differ in length".to_owned());
    }
    let mut lo: Vec<usize> = vec![0; t.shape.len()];
    let mut step: Vec<usize> = vec![1; t.shape.len()];
    let mut shape = t.shape.clone();
    for i in 0..starts.len() {
        let ax = if axes[i] < 0 { axes[i] + r } else { axes[i] };
        if !(0..r).contains(&ax) {
            return Err(format!("axis {} for rank {r}", axes[i]));
        }
        let ax = ax as usize;
        if steps[i] < 1 {
            return Err(format!(
                "step {} (only positive steps are supported)",
                steps[i]
            ));
        }
        let dim = t.shape[ax] as i64;
        let clamp = |v: i64| (if v < 0 { v + dim } else { v }).clamp(0, dim);
        let (s, e) = (clamp(starts[i]), clamp(ends[i]));
        lo[ax] = s as usize;
        step[ax] = steps[i] as usize;
        shape[ax] = if e > s {
            ((e - s + steps[i] - 1) / steps[i]) as usize
        } else {
            0
        };
    }
    elements(&shape)?;
    let (out_st, in_st) = (strides(&shape), strides(&t.shape));
    Ok(gather(t, shape.clone(), |k| {
        (0..shape.len())
            .map(|d| (lo[d] + (k / out_st[d]) % shape[d].max(1) * step[d]) * in_st[d])
            .sum()
    }))
}

/// `Concat` along the `axis` attribute; every input has the same rank, type and other sizes.
fn concat(n: &proto::NodeProto, args: &[Option<&Tensor>]) -> Result<Tensor, String> {
    let parts: Vec<&Tensor> = args.iter().flatten().copied().collect();
    let first = parts.first().ok_or("Concat without inputs")?;
    let r = first.shape.len() as i64;
    let axis = attr_i(n, "axis", 0);
    let ax = if axis < 0 { axis + r } else { axis };
    if !(0..r).contains(&ax) {
        return Err(format!("axis {axis} for rank {r}"));
    }
    let ax = ax as usize;
    let mut shape = first.shape.clone();
    shape[ax] = 0;
    for p in &parts {
        let same_type = matches!(
            (&p.data, &first.data),
            (Data::F32(_), Data::F32(_)) | (Data::I64(_), Data::I64(_))
        );
        let same_sizes = p.shape.len() == first.shape.len()
            && (0..p.shape.len()).all(|d| d == ax || p.shape[d] == first.shape[d]);
        if !(same_type && same_sizes) {
            return Err(format!(
                "inputs of shapes {:?} and {:?} do not concatenate on axis {ax}",
                first.shape, p.shape
            ));
        }
        shape[ax] += p.shape[ax];
    }
    let len = elements(&shape)?;
    let outer: usize = shape[..ax].iter().product();
    let mut f = Vec::new();
    let mut i = Vec::new();
    for o in 0..outer {
        for p in &parts {
            let block: usize = p.shape[ax..].iter().product();
            match &p.data {
                Data::F32(v) => f.extend_from_slice(&v[o * block..(o + 1) * block]),
                Data::I64(v) => i.extend_from_slice(&v[o * block..(o + 1) * block]),
            }
        }
    }
    Ok(match first.data {
        Data::F32(_) if f.len() == len => Tensor::f32(shape, f),
        Data::I64(_) if i.len() == len => Tensor::i64(shape, i),
        _ => return Err("Concat of mixed element types".to_owned()),
    })
}

fn eval_node(n: &proto::NodeProto, args: &[Option<&Tensor>]) -> Result<Tensor, String> {
    let a = || arg(args, 0);
    let b = || arg(args, 1);
    Ok(match n.op_type.as_str() {
        "Identity" => a()?.clone(),
        "Cast" => {
            let t = a()?;
            match attr_i(n, "to", 1) {
                1 | 11 => Tensor::f32(
                    t.shape.clone(),
                    t.to_f64().iter().map(|&x| x as f32).collect(),
                ),
                6 | 7 => Tensor::i64(
                    t.shape.clone(),
                    t.to_f64().iter().map(|&x| x as i64).collect(),
                ),
                other => return Err(format!("cast to data type {other}")),
            }
        }
        "Constant" => {
            if let Some(t) = attr(n, "value").and_then(|a| a.t.as_ref()) {
                tensor_from_proto(t)?
            } else if let Some(a) = attr(n, "value_float") {
                Tensor::f32(Vec::new(), vec![a.f])
            } else if let Some(a) = attr(n, "value_floats") {
                Tensor::f32(vec![a.floats.len()], a.floats.clone())
            } else if let Some(a) = attr(n, "value_int") {
                Tensor::i64(Vec::new(), vec![a.i])
            } else if let Some(a) = attr(n, "value_ints") {
                Tensor::i64(vec![a.ints.len()], a.ints.clone())
            } else {
                return Err("Constant without a tensor, float(s) or int(s) value".to_owned());
            }
        }
        "ConstantOfShape" => {
            let shape = dims_of(a()?)?;
            let len = elements(&shape)?;
            let value = match attr(n, "value").and_then(|v| v.t.as_ref()) {
                Some(t) => tensor_from_proto(t)?,
                None => Tensor::f32(vec![1], vec![0.0]),
            };
            match value.data {
                Data::F32(v) => Tensor::f32(shape, vec![v.first().copied().unwrap_or(0.0); len]),
                Data::I64(v) => Tensor::i64(shape, vec![v.first().copied().unwrap_or(0); len]),
            }
        }
        "Shape" => {
            let t = a()?;
            Tensor::i64(
                vec![t.shape.len()],
                t.shape.iter().map(|&d| d as i64).collect(),
            )
        }
        "Flatten" => {
            let t = a()?;
            let r = t.shape.len() as i64;
            let mut axis = attr_i(n, "axis", 1);
            if axis < 0 {
                axis += r;
            }
            if !(0..=r).contains(&axis) {
                return Err(format!("axis {} for rank {r}", attr_i(n, "axis", 1)));
            }
            let axis = axis as usize;
            Tensor {
                shape: vec![
                    t.shape[..axis].iter().product(),
                    t.shape[axis..].iter().product(),
                ],
                data: t.data.clone(),
            }
        }
        "Reshape" => {
            let t = a()?;
            let spec = b()?.ints()?;
            let shape = resolve_shape(&spec, &t.shape, attr_i(n, "allowzero", 0) != 0)?;
            Tensor {
                shape,
                data: t.data.clone(),
            }
        }
        "Expand" => {
            let t = a()?;
            let spec = dims_of(b()?)?;
            let shape = broadcast_shape(&t.shape, &spec)?;
            let len = elements(&shape)?;
            match &t.data {
                Data::F32(v) => Tensor::f32(
                    shape.clone(),
                    (0..len)
                        .map(|k| v[broadcast_index(k, &shape, &t.shape)])
                        .collect(),
                ),
                Data::I64(v) => Tensor::i64(
                    shape.clone(),
                    (0..len)
                        .map(|k| v[broadcast_index(k, &shape, &t.shape)])
                        .collect(),
                ),
            }
        }
        "Add" => binary(a()?, b()?, |x, y| x + y)?,
        "Sub" => binary(a()?, b()?, |x, y| x - y)?,
        "Mul" => binary(a()?, b()?, |x, y| x * y)?,
        "Div" => binary(a()?, b()?, |x, y| x / y)?,
        "Pow" => binary(a()?, b()?, f64::powf)?,
        "Neg" => match &a()?.data {
            Data::I64(v) => Tensor::i64(
                a()?.shape.clone(),
                v.iter().map(|x| x.wrapping_neg()).collect(),
            ),
            Data::F32(_) => unary(a()?, |x| -x)?,
        },
        "Exp" => unary(a()?, f64::exp)?,
        "Log" => unary(a()?, f64::ln)?,
        "Sqrt" => unary(a()?, f64::sqrt)?,
        "Tanh" => unary(a()?, f64::tanh)?,
        "Relu" => unary(a()?, |x| x.max(0.0))?,
        "Sigmoid" => unary(a()?, |x| 1.0 / (1.0 + (-x).exp()))?,
        "Clip" => {
            // Opset 11+: optional scalar min and max inputs.
            let bound = |i: usize| -> Result<Option<f64>, String> {
                match args.get(i).copied().flatten() {
                    None => Ok(None),
                    Some(t) => match t.to_f64().as_slice() {
                        [v] => Ok(Some(*v)),
                        _ => Err(format!("Clip bound {i} of shape {:?}: a scalar", t.shape)),
                    },
                }
            };
            let (lo, hi) = (bound(1)?, bound(2)?);
            let t = a()?;
            match &t.data {
                Data::I64(v) => Tensor::i64(
                    t.shape.clone(),
                    v.iter()
                        .map(|&x| {
                            let x = lo.map_or(x, |l| x.max(l as i64));
                            hi.map_or(x, |h| x.min(h as i64))
                        })
                        .collect(),
                ),
                Data::F32(_) => unary(t, |x| {
                    let x = lo.map_or(x, |l| x.max(l));
                    hi.map_or(x, |h| x.min(h))
                })?,
            }
        }
        "Slice" => slice(a()?, args)?,
        "Concat" => concat(n, args)?,
        "Gemm" => {
            let (x, w) = (a()?, b()?);
            if x.shape.len() != 2 || w.shape.len() != 2 {
                return Err(format!("Gemm of shapes {:?} and {:?}", x.shape, w.shape));
            }
            let (ta, tb) = (attr_i(n, "transA", 0) != 0, attr_i(n, "transB", 0) != 0);
            let (alpha, beta) = (
                f64::from(attr_f(n, "alpha", 1.0)),
                f64::from(attr_f(n, "beta", 1.0)),
            );
            let (m, k) = if ta {
                (x.shape[1], x.shape[0])
            } else {
                (x.shape[0], x.shape[1])
            };
            let (kb, nn) = if tb {
                (w.shape[1], w.shape[0])
            } else {
                (w.shape[0], w.shape[1])
            };
            if k != kb {
                return Err(format!(
                    "Gemm inner sizes differ: {:?} and {:?} (transA {ta}, transB {tb})",
                    x.shape, w.shape
                ));
            }
            let prod = matmul2(float_of(x, "A")?, (m, k), ta, float_of(w, "B")?, nn, tb);
            let out_shape = vec![m, nn];
            let c = args.get(2).copied().flatten();
            let cv = c.map(|c| (c.to_f64(), c.shape.clone()));
            if let Some((_, cs)) = &cv {
                // C broadcasts to (M, N) one way only.
                if cs.len() > 2 || broadcast_shape(&out_shape, cs)? != out_shape {
                    return Err(format!(
                        "Gemm bias of shape {cs:?} does not broadcast to {out_shape:?}"
                    ));
                }
            }
            let v = (0..m * nn)
                .map(|i| {
                    let mut s = alpha * prod[i];
                    if let Some((cd, cs)) = &cv {
                        s += beta * cd[broadcast_index(i, &out_shape, cs)];
                    }
                    s as f32
                })
                .collect();
            Tensor::f32(out_shape, v)
        }
        "MatMul" => {
            let (x, w) = (a()?, b()?);
            if x.shape.len() != 2 || w.shape.len() != 2 || x.shape[1] != w.shape[0] {
                return Err(format!("MatMul of shapes {:?} and {:?}", x.shape, w.shape));
            }
            let prod = matmul2(
                float_of(x, "A")?,
                (x.shape[0], x.shape[1]),
                false,
                float_of(w, "B")?,
                w.shape[1],
                false,
            );
            Tensor::f32(
                vec![x.shape[0], w.shape[1]],
                prod.iter().map(|&s| s as f32).collect(),
            )
        }
        "ReduceSum" => {
            let t = a()?;
            let r = t.shape.len();
            let axes: Vec<i64> = match args.get(1).copied().flatten() {
                Some(ax) => ax.ints()?,
                None => attr(n, "axes").map(|a| a.ints.clone()).unwrap_or_default(),
            };
            let keep = attr_i(n, "keepdims", 1) != 0;
            if axes.is_empty() && attr_i(n, "noop_with_empty_axes", 0) != 0 {
                return Ok(t.clone());
            }
            let mut axes: Vec<usize> = if axes.is_empty() {
                (0..r).collect()
            } else {
                axes.iter()
                    .map(|&x| {
                        usize::try_from(if x < 0 { x + r as i64 } else { x })
                            .map_err(|_| format!("axis {x}"))
                    })
                    .collect::<Result<_, _>>()?
            };
            axes.sort_unstable();
            axes.dedup();
            if axes.iter().any(|&x| x >= r) {
                return Err(format!("axes {axes:?} for rank {r}"));
            }
            let kept: Vec<usize> = (0..r)
                .map(|d| if axes.contains(&d) { 1 } else { t.shape[d] })
                .collect();
            let len: usize = kept.iter().product();
            let mut acc = vec![0.0f64; len];
            let x = t.to_f64();
            for (k, v) in x.iter().enumerate() {
                // Coordinates of k, with reduced axes set to 0.
                let mut rem = k;
                let mut idx = 0;
                let mut stride = 1;
                for d in (0..r).rev() {
                    let c = rem % t.shape[d];
                    rem /= t.shape[d];
                    if !axes.contains(&d) {
                        idx += c * stride;
                    }
                    stride *= kept[d];
                }
                acc[idx] += v;
            }
            let shape = if keep {
                kept
            } else {
                (0..r)
                    .filter(|d| !axes.contains(d))
                    .map(|d| t.shape[d])
                    .collect()
            };
            match t.data {
                Data::F32(_) => Tensor::f32(shape, acc.iter().map(|&s| s as f32).collect()),
                Data::I64(_) => Tensor::i64(shape, acc.iter().map(|&s| s as i64).collect()),
            }
        }
        other => return Err(format!("operator `{other}` is not supported")),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(op: &str, inputs: &[&str], output: &str) -> proto::NodeProto {
        proto::NodeProto {
            input: inputs.iter().map(|s| (*s).to_owned()).collect(),
            output: vec![output.to_owned()],
            name: output.to_owned(),
            op_type: op.to_owned(),
            attribute: Vec::new(),
            domain: String::new(),
        }
    }

    fn model(nodes: Vec<proto::NodeProto>, init: Vec<proto::TensorProto>, out: &str) -> Vec<u8> {
        proto::ModelProto {
            ir_version: 8,
            producer_name: "test".to_owned(),
            graph: Some(proto::GraphProto {
                node: nodes,
                name: "g".to_owned(),
                initializer: init,
                input: vec![proto::ValueInfoProto {
                    name: "x".to_owned(),
                    r#type: None,
                }],
                output: vec![proto::ValueInfoProto {
                    name: out.to_owned(),
                    r#type: None,
                }],
            }),
            opset_import: vec![proto::OperatorSetIdProto {
                domain: String::new(),
                version: 17,
            }],
            ..Default::default()
        }
        .encode_to_vec()
    }

    fn ints(name: &str, v: &[i64]) -> proto::TensorProto {
        proto::TensorProto {
            dims: vec![v.len() as i64],
            data_type: 7,
            name: name.to_owned(),
            int64_data: v.to_vec(),
            ..Default::default()
        }
    }

    #[test]
    fn slice_concat_and_clip() {
        // x [2, 5]; y = Concat(Clip(x[:, 3:], -1, 1), x[:, 0:3:2]) on axis 1.
        let mut cat = node("Concat", &["tail", "head"], "y");
        cat.attribute.push(proto::AttributeProto {
            name: "axis".to_owned(),
            i: -1,
            r#type: 2,
            ..Default::default()
        });
        let bytes = model(
            vec![
                node("Slice", &["x", "s3", "e9", "ax1"], "t"),
                node("Clip", &["t", "lo", "hi"], "tail"),
                node("Slice", &["x", "s0", "e3", "ax1", "st2"], "head"),
                cat,
            ],
            vec![
                ints("s3", &[3]),
                ints("e9", &[9]),
                ints("s0", &[0]),
                ints("e3", &[3]),
                ints("ax1", &[1]),
                ints("st2", &[2]),
                floats("lo", &[], &[-1.0]),
                floats("hi", &[], &[1.0]),
            ],
            "y",
        );
        let m = OnnxModel::from_bytes(&bytes, "t").expect("load");
        let x = Tensor::f32(
            vec![2, 5],
            vec![0.0, 1.0, 2.0, 3.0, -0.5, 5.0, 6.0, 7.0, -8.0, 0.25],
        );
        let y = m.run(&[("x", x)]).expect("run").remove(0);
        assert_eq!(y.shape, vec![2, 4]);
        assert_eq!(
            y.as_f32().expect("f32"),
            &[1.0, -0.5, 0.0, 2.0, -1.0, 0.25, 5.0, 7.0]
        );
        // Negative starts count from the end; an empty range has size 0.
        let t = Tensor::f32(vec![1, 4], vec![1.0, 2.0, 3.0, 4.0]);
        let starts = Tensor::i64(vec![1], vec![-2]);
        let ends = Tensor::i64(vec![1], vec![100]);
        let axes = Tensor::i64(vec![1], vec![1]);
        let out = slice(&t, &[Some(&t), Some(&starts), Some(&ends), Some(&axes)]).expect("ok");
        assert_eq!(out.as_f32().expect("f32"), &[3.0, 4.0]);
        let empty = Tensor::i64(vec![1], vec![3]);
        let out = slice(&t, &[Some(&t), Some(&empty), Some(&empty), Some(&axes)]).expect("ok");
        assert_eq!(out.shape, vec![1, 0]);
        // Mismatched sizes and negative steps are refused.
        let back = Tensor::i64(vec![1], vec![-1]);
        let err = slice(
            &t,
            &[
                Some(&t),
                Some(&starts),
                Some(&ends),
                Some(&axes),
                Some(&back),
            ],
        )
        .expect_err("negative step");
        assert!(err.contains("step"), "{err}");
        let other = Tensor::f32(vec![2, 3], vec![0.0; 6]);
        let n = node("Concat", &["a", "b"], "y");
        let err = concat(&n, &[Some(&t), Some(&other)]).expect_err("sizes differ");
        assert!(err.contains("concatenate"), "{err}");
    }

    fn floats(name: &str, dims: &[i64], v: &[f32]) -> proto::TensorProto {
        proto::TensorProto {
            dims: dims.to_vec(),
            data_type: 1,
            name: name.to_owned(),
            raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ..Default::default()
        }
    }

    #[test]
    fn gemm_with_transposed_weights_and_broadcast_bias() {
        let mut g = node("Gemm", &["x", "w", "b"], "y");
        g.attribute.push(proto::AttributeProto {
            name: "transB".to_owned(),
            i: 1,
            r#type: 2,
            ..Default::default()
        });
        let bytes = model(
            vec![g],
            vec![
                floats("w", &[2, 3], &[1.0, 2.0, 3.0, -1.0, 0.0, 1.0]),
                floats("b", &[2], &[0.5, -0.5]),
            ],
            "y",
        );
        let m = OnnxModel::from_bytes(&bytes, "mem").expect("loads");
        let x = Tensor::f32(vec![2, 3], vec![1.0, 1.0, 1.0, 0.0, 1.0, 2.0]);
        let y = m.run(&[("x", x)]).expect("runs").remove(0);
        assert_eq!(y.shape, vec![2, 2]);
        // Row 1: [6, 0] + b; row 2: [2+6, 2] + b.
        assert_eq!(y.as_f32().expect("float"), &[6.5, -0.5, 8.5, 1.5]);
    }

    #[test]
    fn silu_reduce_and_reshape() {
        let bytes = model(
            vec![
                node("Sigmoid", &["x"], "s"),
                node("Mul", &["x", "s"], "m"),
                {
                    let mut r = node("ReduceSum", &["m"], "r");
                    r.attribute.push(proto::AttributeProto {
                        name: "keepdims".to_owned(),
                        i: 0,
                        r#type: 2,
                        ..Default::default()
                    });
                    r.attribute.push(proto::AttributeProto {
                        name: "axes".to_owned(),
                        ints: vec![1],
                        r#type: 7,
                        ..Default::default()
                    });
                    r
                },
            ],
            vec![],
            "r",
        );
        let m = OnnxModel::from_bytes(&bytes, "mem").expect("loads");
        let x = Tensor::f32(vec![2, 2], vec![0.0, 1.0, -1.0, 2.0]);
        let r = m.run(&[("x", x)]).expect("runs").remove(0);
        let silu = |x: f64| x / (1.0 + (-x).exp());
        let want = [silu(0.0) + silu(1.0), silu(-1.0) + silu(2.0)];
        assert_eq!(r.shape, vec![2]);
        for (g, w) in r.as_f32().expect("float").iter().zip(want) {
            assert!((f64::from(*g) - w).abs() < 1e-6);
        }
    }

    #[test]
    fn refuses_garbage_and_unknown_operators_by_name() {
        let e =
            OnnxModel::from_bytes(b"\xff\xff\xff\xff garbage", "junk.onnx").expect_err("garbage");
        assert!(e.to_string().contains("junk.onnx"), "{e}");
        let bytes = model(vec![node("Conv", &["x"], "y")], vec![], "y");
        let e = OnnxModel::from_bytes(&bytes, "conv.onnx").expect_err("conv");
        assert!(e.to_string().contains("`Conv`"), "{e}");
        // A missing input is named at run time.
        let bytes = model(vec![node("Add", &["x", "nope"], "y")], vec![], "y");
        let m = OnnxModel::from_bytes(&bytes, "m").expect("loads");
        let e = m
            .run(&[("x", Tensor::f32(vec![1], vec![1.0]))])
            .expect_err("undefined input");
        assert!(e.to_string().contains("`nope`"), "{e}");
    }

    #[test]
    fn spec_corners_flatten_reduce_noop_gemm_bias_and_huge_shapes() {
        let t = Tensor::f32(vec![0, 5], Vec::new());
        let mut f = node("Flatten", &["x"], "y");
        assert_eq!(
            eval_node(&f, &[Some(&t)]).expect("flatten").shape,
            vec![0, 5]
        );
        f.attribute.push(proto::AttributeProto {
            name: "axis".to_owned(),
            i: 3,
            r#type: 2,
            ..Default::default()
        });
        assert!(eval_node(&f, &[Some(&t)]).is_err(), "axis > rank");
        let x = Tensor::f32(vec![2, 2], vec![1.0, 2.0, 3.0, 4.0]);
        let mut r = node("ReduceSum", &["x"], "y");
        r.attribute.push(proto::AttributeProto {
            name: "noop_with_empty_axes".to_owned(),
            i: 1,
            r#type: 2,
            ..Default::default()
        });
        assert_eq!(eval_node(&r, &[Some(&x)]).expect("noop"), x);
        let w = Tensor::f32(vec![2, 2], vec![1.0, 0.0, 0.0, 1.0]);
        let c = Tensor::f32(vec![1, 2, 2], vec![0.0; 4]);
        let g = node("Gemm", &["x", "w", "c"], "y");
        assert!(
            eval_node(&g, &[Some(&x), Some(&w), Some(&c)]).is_err(),
            "rank-3 bias"
        );
        let huge = Tensor::i64(vec![3], vec![1 << 40, 1 << 40, 2]);
        let e = eval_node(&node("ConstantOfShape", &["s"], "y"), &[Some(&huge)]).expect_err("huge");
        assert!(e.contains("larger than"), "{e}");
        let mut k = node("Constant", &[], "y");
        k.attribute.push(proto::AttributeProto {
            name: "value_ints".to_owned(),
            ints: vec![-1, 3],
            r#type: 7,
            ..Default::default()
        });
        assert_eq!(
            eval_node(&k, &[]).expect("ints"),
            Tensor::i64(vec![2], vec![-1, 3])
        );
    }

    #[test]
    fn broadcasting_follows_numpy() {
        assert_eq!(
            broadcast_shape(&[2, 1, 3], &[4, 1]).expect("ok"),
            vec![2, 4, 3]
        );
        assert!(broadcast_shape(&[2, 3], &[4]).is_err());
        let a = Tensor::f32(vec![2, 1], vec![1.0, 2.0]);
        let b = Tensor::f32(vec![3], vec![10.0, 20.0, 30.0]);
        let c = binary(&a, &b, |x, y| x + y).expect("ok");
        assert_eq!(c.shape, vec![2, 3]);
        assert_eq!(
            c.as_f32().expect("float"),
            &[11.0, 21.0, 31.0, 12.0, 22.0, 32.0]
        );
    }
}
