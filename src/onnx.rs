//! A policy as an ONNX model: the graph of [`PolicyNet::act`] followed by
//! [`EnvSpec::action_from_normalized`], operation for operation, with the weights as
//! initializers, written in protobuf's wire form ([`crate::protobuf`]) in the field numbers of
//! `onnx.proto` (ONNX 1.12 and later).
//!
//! Input `obs` `[batch, obs_dim]` f32, output `action` `[batch, act_dim]` f32 in the task's
//! units. Operator set 17 (IR version 8): `Gemm` with the weights as sqt stores them (`[out,
//! in]`, `transB = 1`), `Relu`, `Elu`, `Tanh`, `Concat`, and AvgL1Norm as `Abs`, `ReduceMean`
//! (whose `axes` is still an attribute in opset 17; an input from 18), `Max` with its floor and
//! `Div`. The action map is `Clip` to [-1, 1], then `low + ((a + 1) · 0.5) · (high − low)` in
//! the order sqt computes it, so the rounding is the same.

use sqt_common::{Activation, EnvSpec, Linear, PolicyLayout, PolicyNet, AVG_L1_NORM_EPS};

use crate::protobuf::Message;

/// The ONNX operator set the graph is written in.
pub const OPSET_VERSION: i64 = 17;
/// The IR version that came with opset 17 (ONNX 1.12).
const IR_VERSION: i64 = 8;
/// The graph's input.
pub const INPUT: &str = "obs";
/// The graph's output.
pub const OUTPUT: &str = "action";
/// The name of the batch dimension of the input and the output.
const BATCH: &str = "batch";

// Field numbers of onnx.proto.
const MODEL_IR_VERSION: u32 = 1;
const MODEL_PRODUCER_NAME: u32 = 2;
const MODEL_PRODUCER_VERSION: u32 = 3;
const MODEL_DOC_STRING: u32 = 6;
const MODEL_GRAPH: u32 = 7;
const MODEL_OPSET_IMPORT: u32 = 8;
const MODEL_METADATA_PROPS: u32 = 14;
const OPSET_ID_VERSION: u32 = 2;
const ENTRY_KEY: u32 = 1;
const ENTRY_VALUE: u32 = 2;
const GRAPH_NODE: u32 = 1;
const GRAPH_NAME: u32 = 2;
const GRAPH_INITIALIZER: u32 = 5;
const GRAPH_INPUT: u32 = 11;
const GRAPH_OUTPUT: u32 = 12;
const NODE_INPUT: u32 = 1;
const NODE_OUTPUT: u32 = 2;
const NODE_NAME: u32 = 3;
const NODE_OP_TYPE: u32 = 4;
const NODE_ATTRIBUTE: u32 = 5;
const ATTRIBUTE_NAME: u32 = 1;
const ATTRIBUTE_F: u32 = 2;
const ATTRIBUTE_I: u32 = 3;
const ATTRIBUTE_INTS: u32 = 8;
const ATTRIBUTE_TYPE: u32 = 20;
const TENSOR_DIMS: u32 = 1;
const TENSOR_DATA_TYPE: u32 = 2;
const TENSOR_NAME: u32 = 8;
const TENSOR_RAW_DATA: u32 = 9;
const VALUE_INFO_NAME: u32 = 1;
const VALUE_INFO_TYPE: u32 = 2;
const TYPE_TENSOR_TYPE: u32 = 1;
const TENSOR_TYPE_ELEM_TYPE: u32 = 1;
const TENSOR_TYPE_SHAPE: u32 = 2;
const SHAPE_DIM: u32 = 1;
const DIM_VALUE: u32 = 1;
const DIM_PARAM: u32 = 2;
// Enum values of onnx.proto: TensorProto.DataType FLOAT, AttributeProto.AttributeType
// FLOAT, INT and INTS.
const DATA_TYPE_FLOAT: i64 = 1;
const ATTRIBUTE_TYPE_FLOAT: i64 = 1;
const ATTRIBUTE_TYPE_INT: i64 = 2;
const ATTRIBUTE_TYPE_INTS: i64 = 7;

/// The ONNX model of `net` acting on `spec`'s task: `obs` in, `action` in the task's units
/// out. `producer_version` and `metadata` (key, value pairs) go into the model as they are.
///
/// # Panics
/// If `spec`'s action bounds do not have the policy's action width (the caller pairs a policy
/// with the env it was trained on).
pub fn policy_model(
    net: &PolicyNet,
    spec: &EnvSpec,
    producer_version: &str,
    metadata: &[(&str, String)],
) -> Vec<u8> {
    let layout = net.layout();
    let act_dim = layout.act_dim();
    assert!(
        spec.action_low.len() == act_dim && spec.action_high.len() == act_dim,
        "action bounds of the policy's width"
    );
    let mut graph = Graph::default();
    let layers = net.linear_layers();
    let pre_tanh = match layout {
        PolicyLayout::Mlp { hidden, .. } => graph.mlp_actor(*hidden, &layers),
        PolicyLayout::Td7 { .. } => graph.td7_actor(&layers),
    };
    let normalized = graph.node("Tanh", "actor.tanh", &[&pre_tanh], vec![]);
    graph.output_in_task_units(&normalized, spec);

    let body = graph.into_message(layout.obs_dim(), act_dim);

    let mut opset = Message::new();
    opset.varint(OPSET_ID_VERSION, OPSET_VERSION);
    let mut model = Message::new();
    model
        .varint(MODEL_IR_VERSION, IR_VERSION)
        .string(MODEL_PRODUCER_NAME, "sqt")
        .string(MODEL_PRODUCER_VERSION, producer_version)
        .string(
            MODEL_DOC_STRING,
            &format!(
                "sqt policy {}: obs [batch, {}] -> action [batch, {act_dim}] in the task's units",
                layout.describe(),
                layout.obs_dim()
            ),
        )
        .message(MODEL_GRAPH, &body)
        .message(MODEL_OPSET_IMPORT, &opset);
    for (key, value) in metadata {
        let mut entry = Message::new();
        entry.string(ENTRY_KEY, key).string(ENTRY_VALUE, value);
        model.message(MODEL_METADATA_PROPS, &entry);
    }
    model.into_bytes()
}

/// The nodes and initializers of a graph being built; every node has one output, named as
/// the node is.
#[derive(Default)]
struct Graph {
    nodes: Vec<Message>,
    initializers: Vec<Message>,
}

impl Graph {
    /// The MLP actor's layers, `hidden` between them; returns the pre-tanh output.
    fn mlp_actor(&mut self, hidden: Activation, layers: &[Linear<'_>]) -> String {
        let mut x = INPUT.to_owned();
        for (i, layer) in layers.iter().enumerate() {
            x = self.linear(&format!("actor.l{i}"), &x, layer);
            if i + 1 < layers.len() {
                x = self.activation(hidden, &format!("actor.act{i}"), &x);
            }
        }
        x
    }

    /// TD7's actor on the fixed encoder's z_s; returns the pre-tanh output.
    fn td7_actor(&mut self, layers: &[Linear<'_>]) -> String {
        let [f0, f1, f2, a0, a1, a2, a3] = layers else {
            unreachable!("PolicyLayout::Td7 has seven linear layers")
        };
        // The fixed encoder's f: z_s = AvgL1Norm(L(ELU(L(ELU(L(s)))))).
        let x = self.linear("f.l0", INPUT, f0);
        let x = self.elu("f.elu0", &x);
        let x = self.linear("f.l1", &x, f1);
        let x = self.elu("f.elu1", &x);
        let x = self.linear("f.l2", &x, f2);
        let zs = self.avg_l1_norm("zs", &x);
        // The actor: [AvgL1Norm(L(s)), z_s] → L ReLU → L ReLU → L.
        let x = self.linear("actor.l0", INPUT, a0);
        let x = self.avg_l1_norm("actor.norm0", &x);
        let x = self.node(
            "Concat",
            "actor.cat",
            &[&x, &zs],
            vec![int_attribute("axis", 1)],
        );
        let x = self.linear("actor.l1", &x, a1);
        let x = self.node("Relu", "actor.relu1", &[&x], vec![]);
        let x = self.linear("actor.l2", &x, a2);
        let x = self.node("Relu", "actor.relu2", &[&x], vec![]);
        self.linear("actor.l3", &x, a3)
    }

    /// The graph as an ONNX `GraphProto`, `obs_dim` wide in and `act_dim` wide out.
    fn into_message(self, obs_dim: usize, act_dim: usize) -> Message {
        let mut body = Message::new();
        body.string(GRAPH_NAME, "sqt_policy");
        for node in &self.nodes {
            body.message(GRAPH_NODE, node);
        }
        for tensor in &self.initializers {
            body.message(GRAPH_INITIALIZER, tensor);
        }
        body.message(GRAPH_INPUT, &value_info(INPUT, obs_dim))
            .message(GRAPH_OUTPUT, &value_info(OUTPUT, act_dim));
        body
    }

    /// An f32 initializer of shape `dims` (none: a scalar); returns its name.
    fn constant(&mut self, name: &str, dims: &[usize], values: &[f32]) -> String {
        debug_assert_eq!(dims.iter().product::<usize>(), values.len());
        let mut tensor = Message::new();
        for &d in dims {
            tensor.varint(TENSOR_DIMS, d as i64);
        }
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        tensor
            .varint(TENSOR_DATA_TYPE, DATA_TYPE_FLOAT)
            .string(TENSOR_NAME, name)
            .bytes(TENSOR_RAW_DATA, &raw);
        self.initializers.push(tensor);
        name.to_owned()
    }

    /// A node `op_type(inputs)` named `name`; returns its output's name, `name`.
    fn node(
        &mut self,
        op_type: &str,
        name: &str,
        inputs: &[&str],
        attributes: Vec<Message>,
    ) -> String {
        let mut node = Message::new();
        for input in inputs {
            node.string(NODE_INPUT, input);
        }
        node.string(NODE_OUTPUT, name)
            .string(NODE_NAME, name)
            .string(NODE_OP_TYPE, op_type);
        for attribute in &attributes {
            node.message(NODE_ATTRIBUTE, attribute);
        }
        self.nodes.push(node);
        name.to_owned()
    }

    /// y = x Wᵀ + b over a batch, with W as sqt stores it (`[out, in]`).
    fn linear(&mut self, name: &str, x: &str, layer: &Linear<'_>) -> String {
        let weight = self.constant(
            &format!("{name}.weight"),
            &[layer.outputs, layer.inputs],
            layer.weight,
        );
        let bias = self.constant(&format!("{name}.bias"), &[layer.outputs], layer.bias);
        self.node(
            "Gemm",
            name,
            &[x, &weight, &bias],
            vec![int_attribute("transB", 1)],
        )
    }

    fn activation(&mut self, activation: Activation, name: &str, x: &str) -> String {
        match activation {
            Activation::Relu => self.node("Relu", name, &[x], vec![]),
        }
    }

    /// ELU with α = 1: x for x > 0, else eˣ − 1.
    fn elu(&mut self, name: &str, x: &str) -> String {
        self.node("Elu", name, &[x], vec![float_attribute("alpha", 1.0)])
    }

    /// AvgL1Norm over the feature axis: x / max(mean |x|, eps).
    fn avg_l1_norm(&mut self, name: &str, x: &str) -> String {
        let abs = self.node("Abs", &format!("{name}.abs"), &[x], vec![]);
        let mean = self.node(
            "ReduceMean",
            &format!("{name}.mean"),
            &[&abs],
            vec![ints_attribute("axes", &[1]), int_attribute("keepdims", 1)],
        );
        let eps = self.constant(&format!("{name}.eps"), &[], &[AVG_L1_NORM_EPS]);
        let denominator = self.node(
            "Max",
            &format!("{name}.denominator"),
            &[&mean, &eps],
            vec![],
        );
        self.node("Div", name, &[x, &denominator], vec![])
    }

    /// [`EnvSpec::action_from_normalized`]: the graph's output, `low + ((clip(a, -1, 1) + 1)
    /// · 0.5) · (high − low)`.
    fn output_in_task_units(&mut self, normalized: &str, spec: &EnvSpec) {
        let act_dim = spec.action_low.len();
        let range: Vec<f32> = spec
            .action_high
            .iter()
            .zip(&spec.action_low)
            .map(|(hi, lo)| hi - lo)
            .collect();
        let minus_one = self.constant("action.minus_one", &[], &[-1.0]);
        let one = self.constant("action.one", &[], &[1.0]);
        let half = self.constant("action.half", &[], &[0.5]);
        let range = self.constant("action.range", &[act_dim], &range);
        let low = self.constant("action.low", &[act_dim], &spec.action_low);
        let x = self.node(
            "Clip",
            "action.clipped",
            &[normalized, &minus_one, &one],
            vec![],
        );
        let x = self.node("Add", "action.shifted", &[&x, &one], vec![]);
        let x = self.node("Mul", "action.halved", &[&x, &half], vec![]);
        let x = self.node("Mul", "action.scaled", &[&x, &range], vec![]);
        self.node("Add", OUTPUT, &[&low, &x], vec![]);
    }
}

fn int_attribute(name: &str, value: i64) -> Message {
    let mut a = Message::new();
    a.string(ATTRIBUTE_NAME, name)
        .varint(ATTRIBUTE_TYPE, ATTRIBUTE_TYPE_INT)
        .varint(ATTRIBUTE_I, value);
    a
}

fn ints_attribute(name: &str, values: &[i64]) -> Message {
    let mut a = Message::new();
    a.string(ATTRIBUTE_NAME, name)
        .varint(ATTRIBUTE_TYPE, ATTRIBUTE_TYPE_INTS);
    for &v in values {
        a.varint(ATTRIBUTE_INTS, v);
    }
    a
}

fn float_attribute(name: &str, value: f32) -> Message {
    let mut a = Message::new();
    a.string(ATTRIBUTE_NAME, name)
        .varint(ATTRIBUTE_TYPE, ATTRIBUTE_TYPE_FLOAT)
        .float(ATTRIBUTE_F, value);
    a
}

/// A graph input or output: f32 `[batch, width]`.
fn value_info(name: &str, width: usize) -> Message {
    let mut batch = Message::new();
    batch.string(DIM_PARAM, BATCH);
    let mut features = Message::new();
    features.varint(DIM_VALUE, width as i64);
    let mut shape = Message::new();
    shape
        .message(SHAPE_DIM, &batch)
        .message(SHAPE_DIM, &features);
    let mut tensor = Message::new();
    tensor
        .varint(TENSOR_TYPE_ELEM_TYPE, DATA_TYPE_FLOAT)
        .message(TENSOR_TYPE_SHAPE, &shape);
    let mut ty = Message::new();
    ty.message(TYPE_TENSOR_TYPE, &tensor);
    let mut info = Message::new();
    info.string(VALUE_INFO_NAME, name)
        .message(VALUE_INFO_TYPE, &ty);
    info
}
