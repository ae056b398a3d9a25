"""Identification of mPI weights: regressor, recursive databases, the constrained QP (PIQP)."""

from pzctl.ident.database import Database, DatabaseWindow
from pzctl.ident.grids import Grids, grids_from_stroke
from pzctl.ident.online import IdentUpdate, OnlineIdentifier
from pzctl.ident.qp import IdentQP, QPSettings, SolveResult, params_from_weights, weights_from_params
from pzctl.ident.regressor import RegressorState, regressor

__all__ = [
    "Database",
    "DatabaseWindow",
    "Grids",
    "IdentQP",
    "IdentUpdate",
    "OnlineIdentifier",
    "QPSettings",
    "RegressorState",
    "SolveResult",
    "grids_from_stroke",
    "params_from_weights",
    "regressor",
    "weights_from_params",
]
