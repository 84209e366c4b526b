"""A small ONNX graph builder used by the model exporters (straight from the weights with ``onnx.helper``).

Every constant and node gets a unique name from a running counter; :meth:`Graph.model` wraps the nodes into
a checked model at the project's opset and IR version (IR 8: readable by onnxruntime 1.15+, the extension
ships 1.23 / 1.32).  Needs the ``onnx`` package, i.e. only in the training interpreter.
"""
from __future__ import annotations

import numpy as np

OPSET = 17
IR_VERSION = 8


class Graph:
    def __init__(self, name: str):
        from onnx import helper
        self.h = helper
        self.name = name
        self.nodes, self.inits = [], []
        self._n = 0

    def const(self, array: np.ndarray, hint: str) -> str:
        from onnx import numpy_helper
        self._n += 1
        name = f"{hint}_{self._n}"
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def op(self, kind: str, inputs: list, out: str | None = None, **attrs) -> str:
        self._n += 1
        out = out or f"{kind.lower()}_{self._n}"
        self.nodes.append(self.h.make_node(kind, inputs, [out], name=f"{kind}_{self._n}", **attrs))
        return out

    def gemm(self, x: str, weight, bias, hint: str, out=None, trans_b=1) -> str:
        ins = [x, self.const(np.asarray(weight, np.float32), hint + "_w")]
        if bias is not None:
            ins.append(self.const(np.asarray(bias, np.float32), hint + "_b"))
        return self.op("Gemm", ins, out, transB=trans_b)

    def model(self, inputs, outputs, doc: str):
        """The checked ModelProto; ``inputs`` / ``outputs`` are [(name, shape)] of float32 tensors."""
        from onnx import TensorProto, checker
        h = self.h
        graph = h.make_graph(self.nodes, self.name,
                             [h.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs],
                             [h.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs],
                             initializer=self.inits)
        m = h.make_model(graph, opset_imports=[h.make_opsetid("", OPSET)], producer_name="deep4d",
                         doc_string=doc)
        m.ir_version = IR_VERSION
        checker.check_model(m)
        return m
