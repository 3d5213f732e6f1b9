"""eliminate-dead-code: drop what no graph output depends on.

Removes (counted separately in ``stats["removed"]``):

- ``nodes``: nodes none of whose outputs reaches a graph output (reverse reachability from
  the graph outputs, O(nodes + edges); standard ONNX ops have no side effects, so an
  unobserved node cannot change any output);
- ``initializers``: initializers read by no remaining node (subgraph references included)
  and not themselves graph outputs;
- ``value_info``: entries naming tensors that no longer exist.

Graph inputs are the model's interface and are never removed, even when unused.
Preconditions: none (the graph may be in any node order).
"""

from __future__ import annotations

import onnx

from lsc.ir.graph import node_inputs, remove_unused_initializers
from lsc.passes.base import Pass, PassContext, PassResult, register


def eliminate_dead_code(graph: onnx.GraphProto) -> dict[str, int]:
    """Edit ``graph`` in place; returns how many nodes, initializers, value_infos went."""
    nodes = list(graph.node)
    producer: dict[str, int] = {}
    for i, n in enumerate(nodes):
        for out in n.output:
            if out:
                producer[out] = i
    live = [False] * len(nodes)
    stack = [producer[o.name] for o in graph.output if o.name in producer]
    while stack:
        i = stack.pop()
        if live[i]:
            continue
        live[i] = True
        for inp in node_inputs(nodes[i]):
            j = producer.get(inp)
            if j is not None and not live[j]:
                stack.append(j)
    removed_nodes = live.count(False)
    if removed_nodes:
        keep = [n for n, alive in zip(nodes, live) if alive]
        del graph.node[:]
        graph.node.extend(keep)
    removed_inits = remove_unused_initializers(graph)
    names = {i.name for i in graph.input} | {t.name for t in graph.initializer}
    for n in graph.node:
        names.update(n.output)
    keep_vi = [v for v in graph.value_info if v.name in names]
    removed_vi = len(graph.value_info) - len(keep_vi)
    if removed_vi:
        del graph.value_info[:]
        graph.value_info.extend(keep_vi)
    return {"nodes": removed_nodes, "initializers": removed_inits, "value_info": removed_vi}


@register
class EliminateDeadCode(Pass):
    """Nodes reaching no graph output, unused initializers, stale value_info."""

    name = "eliminate-dead-code"
    description = "remove nodes, initializers and value_info no graph output depends on"

    def run(self, model: onnx.ModelProto, ctx: PassContext) -> PassResult:
        removed = eliminate_dead_code(model.graph)
        return PassResult(model, sum(removed.values()), {"removed": removed})
