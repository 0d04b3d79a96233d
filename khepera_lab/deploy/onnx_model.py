"""A policy as one ONNX file: the numpy actor's forward pass as a graph, for onnxruntime, ROS 2 nodes and
anything else that reads ONNX.

Input ``observation`` (float32, batch × inputs, the features in the policy's metadata order), output
``wheel_speeds`` (float32, batch × 2: v_left, v_right in m/s). The clipping, the division by the scale,
the layers, the tanh, the (forward, turn) reading of a unicycle policy and the wheel limit are all in
the graph, so the file is a drop-in for :class:`~khepera_lab.controllers.ddpg.NumpyActor`. The model's
metadata names the inputs and outputs (``observation_names``, ``output_names``, ``units``) and the
checkpoint's sha256. Opset 17, so that onnxruntime builds of several years read it. Needs the ``onnx``
package (the ``export`` extra).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from khepera_lab.deploy.policy import OUTPUT_NAMES, ExportablePolicy, ExportError, write_inside

MODEL = "policy.onnx"
OPSET = 17
INPUT = "observation"
OUTPUT = "wheel_speeds"


def build_model(policy: ExportablePolicy, digest: str = ""):
    """The ONNX ``ModelProto`` of ``policy`` (checked with ``onnx.checker``)."""
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise ExportError("--format onnx needs the onnx package: pip install 'khepera-lab[export]'") from None
    spec = policy.spec
    constants: list = []

    def constant(name: str, value: np.ndarray) -> str:
        constants.append(numpy_helper.from_array(np.asarray(value, dtype=np.float32), name))
        return name

    nodes = [
        helper.make_node("Max", [INPUT, constant("low", np.array(spec.observation_low))], ["above_low"]),
        helper.make_node("Min", ["above_low", constant("high", np.array(spec.observation_high))], ["clipped"]),
        helper.make_node("Div", ["clipped", constant("scale", np.array(spec.observation_scale))], ["x0"]),
    ]
    last = len(policy.layers) - 1
    current = "x0"
    for k, (weight, bias) in enumerate(policy.layers):
        kernel = constant(f"layer_{k}.weight_t", weight.T)
        offset = constant(f"layer_{k}.bias", bias)
        nodes.append(helper.make_node("MatMul", [current, kernel], [f"mm_{k}"]))
        nodes.append(helper.make_node("Add", [f"mm_{k}", offset], [f"pre_{k}"]))
        activation = "Tanh" if k == last or spec.activation == "tanh" else "Relu"
        current = f"act_{k}"
        nodes.append(helper.make_node(activation, [f"pre_{k}"], [current]))
    if spec.output == "unicycle":
        nodes += [
            helper.make_node("Max", [current, constant("minus_one", np.array(-1.0))], ["share_low"]),
            helper.make_node("Min", ["share_low", constant("one", np.array(1.0))], ["shares"]),
            # (forward, turn) @ [[1, 1], [-1, 1]] = (forward - turn, forward + turn)
            helper.make_node("MatMul", ["shares", constant("mix", np.array([[1.0, 1.0], [-1.0, 1.0]]))], ["lr"]),
            helper.make_node("Abs", ["lr"], ["lr_abs"]),
            helper.make_node("ReduceMax", ["lr_abs"], ["lr_most"], axes=[-1], keepdims=1),
            helper.make_node("Max", ["lr_most", "one"], ["lr_scale"]),
            helper.make_node("Div", ["lr", "lr_scale"], ["wheel_shares"]),
        ]
        current = "wheel_shares"
    nodes.append(helper.make_node("Mul", [current, constant("wheel_limit", np.array(spec.wheel_limit))], [OUTPUT]))
    graph = helper.make_graph(
        nodes,
        "khepera_policy",
        [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["batch", policy.inputs])],
        [helper.make_tensor_value_info(OUTPUT, TensorProto.FLOAT, ["batch", 2])],
        initializer=constants,
    )
    graph.input[0].doc_string = "features in order: " + ", ".join(spec.observation_names)
    graph.output[0].doc_string = "v_left, v_right (m/s)"
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="khepera-lab")
    model.ir_version = 8  # what onnxruntime 1.14 and later read
    metadata = {
        "observation_names": json.dumps(list(spec.observation_names)),
        "output_names": json.dumps(list(OUTPUT_NAMES)),
        "units": json.dumps({"wheel_speeds": "m/s"}),
        "checkpoint_sha256": digest,
    }
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model, full_check=True)
    return model


def write_onnx(policy: ExportablePolicy, folder: Path) -> list[Path]:
    """Write ``policy.onnx`` into ``folder``; returns its path in a list."""
    digest = hashlib.sha256(Path(policy.source).read_bytes()).hexdigest()
    model = build_model(policy, digest)
    return [write_inside(folder, MODEL, model.SerializeToString())]
