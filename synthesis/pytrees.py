"""JAX pytree registration of the runtime's parameter dataclasses (synthesis side only).

The runtime never imports jax; synthesis registers the frozen dataclasses so a batch of
plants is one ``PlantParams`` whose leaves are arrays, and ``jax.vmap`` maps over it.
"""

from __future__ import annotations

import dataclasses

import jax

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
    _REGISTERED = True


register_pytrees()


def _register_controller_params() -> None:
    """Controller laws' parameter dataclasses: arrays are leaves, periods are static."""
    from runtime.control.lqg import LqgParams, StateSpaceControllerParams
    from runtime.control.pressure import PressureLoopParams

    for cls, meta in (
        (LqgParams, ["dt"]),
        (StateSpaceControllerParams, ["dt"]),
        (PressureLoopParams, []),
    ):
        names = [f.name for f in dataclasses.fields(cls) if f.name not in meta]
        jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=meta)


_register_controller_params()
