"""JAX pytree registration of the runtime's parameter dataclasses (synthesis side only).

The runtime never imports jax; synthesis registers the frozen dataclasses so a batch of
plants is one ``PlantParams`` whose leaves are arrays, and ``jax.vmap`` maps over it.
Each module that traces with them calls :func:`register_pytrees` where it is defined
(idempotent), rather than relying on an import's side effect.
"""

from __future__ import annotations

import dataclasses

import jax

from runtime.control.lqg import LqgParams, StateSpaceControllerParams
from runtime.control.pressure import PressureLoopParams
from runtime.physics import params as P

_REGISTERED = False


def register_pytrees() -> None:
    """Register every parameter dataclass with JAX (idempotent)."""
    global _REGISTERED
    if _REGISTERED:
        return
    for cls in (
        P.GasParams,
        P.ValveParams,
        P.SupplyParams,
        P.BladderParams,
        P.BypassParams,
        P.ArmParams,
        P.FrictionParams,
        P.PendulumParams,
        P.SensorParams,
    ):
        names = [f.name for f in dataclasses.fields(cls)]
        jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])
    groups = [f.name for f in dataclasses.fields(P.PlantParams) if f.name != "provenance"]
    jax.tree_util.register_dataclass(P.PlantParams, data_fields=groups, meta_fields=["provenance"])
    # the controller laws' parameters: arrays are leaves, periods are static
    for cls, meta in (
        (LqgParams, ["dt"]),
        (StateSpaceControllerParams, ["dt"]),
        (PressureLoopParams, []),
    ):
        names = [f.name for f in dataclasses.fields(cls) if f.name not in meta]
        jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=meta)
    _REGISTERED = True
