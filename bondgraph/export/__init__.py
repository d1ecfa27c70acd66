"""Export stage: FMI 2.0 FMUs built from generated model C.

Takes generated model C (``bondgraph/codegen/bg_model.h``) plus an
:class:`FmuDescription`; returns an ``.fmu`` archive (:func:`build_fmu`).
"""
from .description import (
    FmuDependency,
    FmuDescription,
    FmuExperiment,
    FmuInput,
    FmuOutput,
    FmuParameter,
    FmuSolverSettings,
    FmuState,
    ValueReferenceLayout,
    render_model_description,
    value_reference_layout,
)
from .fmu import build_fmu

__all__ = [
    "FmuDependency",
    "FmuDescription",
    "FmuExperiment",
    "FmuInput",
    "FmuOutput",
    "FmuParameter",
    "FmuSolverSettings",
    "FmuState",
    "ValueReferenceLayout",
    "build_fmu",
    "render_model_description",
    "value_reference_layout",
]
