"""Cut an ONNX model down to the nodes that some of its outputs need (pure Python: no onnx package).

onnxruntime computes EVERY node of a graph on each run, whichever outputs are fetched (measured with
onnxruntime 1.32: fetching a cheap output of a graph that also has an expensive one takes as long as fetching
the expensive one, with or without ``RunOptions.only_execute_path_to_fetches``).  The appearance decoder has one
output per level of detail; to pay only for the levels a consumer needs, :func:`prune_outputs` rewrites the
serialised model so that it keeps only the wanted outputs, the nodes they depend on and the initializers those
nodes read, and the decoder opens a session on that.

Blender has onnxruntime but not the ``onnx`` package, so this reads and writes the protobuf wire format itself.
It handles what ONNX files consist of (fields of wire types varint, 64-bit, length-delimited and 32-bit) and
keeps every field it does not need to change byte for byte; graphs with subgraphs (If/Loop/Scan) are left
whole, since their nodes can read outer values.
"""
from __future__ import annotations

from ..core.errors import Deep4DError

# Field numbers (onnx/onnx.proto).
_MODEL_GRAPH = 7
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_OUTPUT, _GRAPH_VALUE_INFO, _GRAPH_SPARSE_INIT = 1, 5, 12, 13, 15
_NODE_INPUT, _NODE_OUTPUT, _NODE_ATTRIBUTE = 1, 2, 5
_ATTR_G, _ATTR_GRAPHS = 6, 11
_TENSOR_NAME = 8
_VALUE_INFO_NAME = 1
_SPARSE_VALUES = 1


class _Malformed(ValueError):
    pass


def _varint(buf, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise _Malformed("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise _Malformed("varint too long")


def _encode_varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _fields(buf, start: int = 0, end: int | None = None):
    """Yield (field number, wire type, payload slice start, payload end, field start) of a message."""
    pos = start
    end = len(buf) if end is None else end
    while pos < end:
        field_start = pos
        tag, pos = _varint(buf, pos)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            _, pos2 = _varint(buf, pos)
            yield number, wire, pos, pos2, field_start
        elif wire == 1:
            yield number, wire, pos, pos + 8, field_start
            pos2 = pos + 8
        elif wire == 2:
            n, p = _varint(buf, pos)
            pos2 = p + n
            yield number, wire, p, pos2, field_start
        elif wire == 5:
            yield number, wire, pos, pos + 4, field_start
            pos2 = pos + 4
        else:
            raise _Malformed(f"unsupported wire type {wire}")
        if pos2 > end:
            raise _Malformed("field runs past the end of its message")
        pos = pos2


def _strings(buf, start, end, number) -> list[str]:
    return [bytes(buf[a:b]).decode("utf-8") for n, w, a, b, _ in _fields(buf, start, end) if n == number and w == 2]


def _node_has_subgraph(buf, start, end) -> bool:
    for n, w, a, b, _ in _fields(buf, start, end):
        if n == _NODE_ATTRIBUTE and w == 2:
            for n2, w2, _a2, _b2, _ in _fields(buf, a, b):
                if n2 in (_ATTR_G, _ATTR_GRAPHS) and w2 == 2:
                    return True
    return False


def _length_delimited(number: int, payload: bytes) -> bytes:
    return _encode_varint((number << 3) | 2) + _encode_varint(len(payload)) + payload


def graph_outputs(model_bytes: bytes) -> list[str]:
    """Names of the graph's outputs, in order."""
    buf = memoryview(model_bytes)
    for n, w, a, b, _ in _fields(buf):
        if n == _MODEL_GRAPH and w == 2:
            return [_strings(buf, a2, b2, _VALUE_INFO_NAME)[0] for n2, w2, a2, b2, _ in _fields(buf, a, b)
                    if n2 == _GRAPH_OUTPUT and w2 == 2]
    raise _Malformed("no graph")


def prune_outputs(model_bytes: bytes, keep: list[str], where: str = "model") -> bytes:
    """The model reduced to the outputs ``keep`` and what they need.  Raises Deep4DError on a bad file."""
    try:
        return _prune(memoryview(model_bytes), list(keep))
    except (_Malformed, UnicodeDecodeError, IndexError) as e:
        raise Deep4DError(f"{where}: corrupted or not a Deep4D ONNX model ({e})") from None


def _prune(buf, keep: list[str]) -> bytes:
    graph = None
    for n, w, a, b, fs in _fields(buf):
        if n == _MODEL_GRAPH and w == 2:
            graph = (a, b, fs)
    if graph is None:
        raise _Malformed("no graph")
    ga, gb, gfs = graph
    fields = list(_fields(buf, ga, gb))
    out_names = [(_strings(buf, a, b, _VALUE_INFO_NAME) or [""])[0] for n, w, a, b, _ in fields
                 if n == _GRAPH_OUTPUT and w == 2]
    missing = [k for k in keep if k not in out_names]
    if missing:
        raise _Malformed(f"no output named {missing[0]!r}")
    nodes = [(a, b, fs) for n, w, a, b, fs in fields if n == _GRAPH_NODE and w == 2]
    if any(_node_has_subgraph(buf, a, b) for a, b, _ in nodes):
        needed_nodes = set(range(len(nodes)))
        needed = None
    else:
        needed = set(keep)
        needed_nodes = set()
        for i in range(len(nodes) - 1, -1, -1):      # nodes are stored in topological order
            a, b, _ = nodes[i]
            outs = _strings(buf, a, b, _NODE_OUTPUT)
            if any(o in needed for o in outs):
                needed_nodes.add(i)
                needed.update(x for x in _strings(buf, a, b, _NODE_INPUT) if x)
    parts = []
    node_i = 0
    for n, w, a, b, fs in fields:
        raw = bytes(buf[fs:b])
        if n == _GRAPH_NODE and w == 2:
            if node_i in needed_nodes:
                parts.append(raw)
            node_i += 1
        elif n == _GRAPH_OUTPUT and w == 2:
            if (_strings(buf, a, b, _VALUE_INFO_NAME) or [""])[0] in keep:
                parts.append(raw)
        elif n == _GRAPH_INITIALIZER and w == 2 and needed is not None:
            if (_strings(buf, a, b, _TENSOR_NAME) or [""])[0] in needed:
                parts.append(raw)
        elif n == _GRAPH_SPARSE_INIT and w == 2 and needed is not None:
            name = None
            for n2, w2, a2, b2, _ in _fields(buf, a, b):
                if n2 == _SPARSE_VALUES and w2 == 2:
                    name = (_strings(buf, a2, b2, _TENSOR_NAME) or [""])[0]
            if name in needed:
                parts.append(raw)
        elif n == _GRAPH_VALUE_INFO and w == 2 and needed is not None:
            if (_strings(buf, a, b, _VALUE_INFO_NAME) or [""])[0] in needed:
                parts.append(raw)
        else:
            parts.append(raw)
    new_graph = _length_delimited(_MODEL_GRAPH, b"".join(parts))
    return bytes(buf[:gfs]) + new_graph + bytes(buf[gb:])
