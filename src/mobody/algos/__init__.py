"""Offline RL algorithms, one file each, all of the shape `mobody.algos.protocol.Algorithm`.

The registry `ALGORITHMS` lives in `mobody.algos.registry`. This package file imports nothing, so
the protocol (`protocol`, `base`) can be imported by the layers below the algorithms (the
compiled chunk, `mobody.chunks`) without importing every algorithm (docs/architecture.md).
"""
