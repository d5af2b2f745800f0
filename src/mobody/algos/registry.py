"""The one registry of algorithms: the CLI's `--algo` choices and per-algorithm options, the grid
runner and the benchmarks are generated from it. Adding an algorithm is one new file and one
entry in the tuple below (docs/architecture.md)."""

from mobody.algos import bosa, cql, dara, igdf, iql, lodada, mobody, mopo, otdf, reag, srpo, td3bc
from mobody.algos.protocol import AlgorithmModule, from_module

ALGORITHMS: dict[str, AlgorithmModule] = {
    module.NAME: from_module(module)
    for module in (td3bc, iql, dara, mopo, mobody, bosa, srpo, cql, reag, igdf, otdf, lodada)
}
"""name -> the algorithm (its module, with the protocol's defaults for the hooks it leaves out)."""
