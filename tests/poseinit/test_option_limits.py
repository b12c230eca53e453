"""The initializers' (and the calibration solver's) options records declare their ranges with their
fields (``rigcore.config.limits``); ``rigcore.config.check_limits`` rejects a value out of
range, naming the record and the field."""

from __future__ import annotations

import dataclasses

import pytest

from calibration.solve import SolveOptions
from poseinit.roi import RoiOptions
from poseinit.silhouette.database import DatabaseOptions
from poseinit.silhouette.extract import ExtractionOptions
from poseinit.silhouette.matching import MatchOptions
from poseinit.silhouette.options import (
    EdgeRankOptions,
    GateOptions,
    RangeOptions,
    RegionOptions,
    ResectionOptions,
    VerifyOptions,
)
from poseinit.silhouette.shape_context import ShapeContextParams
from poseinit.silhouette.signature import SignatureParams
from poseinit.silhouette.wireframe import WireframeOptions
from poseinit.svd.features import FeatureOptions
from poseinit.svd.grouping import GroupingOptions
from poseinit.svd.hypotheses import HypothesisOptions
from poseinit.svd.initializer import SvdOptions
from poseinit.svd.preprocess import PreprocessOptions
from poseinit.svd.scoring import ScoreOptions
from rigcore.errors import ConfigError

RECORDS = [RoiOptions, PreprocessOptions, FeatureOptions, GroupingOptions, HypothesisOptions,
           ScoreOptions, SvdOptions, ExtractionOptions, MatchOptions, WireframeOptions,
           DatabaseOptions, ShapeContextParams, SignatureParams, RangeOptions, RegionOptions,
           ResectionOptions, EdgeRankOptions, VerifyOptions, GateOptions,
           SolveOptions]


def _below(md: dataclasses.Field) -> float:
    """A value just outside the field's lower limit (or above its upper one)."""
    m = md.metadata
    if m.get("ge") is not None:
        return m["ge"] - 1
    if m.get("gt") is not None:
        return m["gt"]
    return m["le"] + 1 if m.get("le") is not None else m["lt"]


@pytest.mark.parametrize("cls", RECORDS, ids=lambda c: c.__name__)
def test_every_declared_limit_is_checked_and_named(cls):
    limited = [f for f in dataclasses.fields(cls)
               if f.metadata and any(f.metadata.get(k) is not None for k in ("ge", "gt", "le", "lt"))]
    assert limited, f"{cls.__name__} declares no limits"
    cls()  # the defaults are within them
    for f in limited:
        with pytest.raises(ConfigError, match=rf"{cls.__name__}\.{f.name}: .*allowed"):
            cls(**{f.name: _below(f)})
        with pytest.raises(ValueError, match=rf"{cls.__name__}\.{f.name}: expected a finite"):
            cls(**{f.name: float("nan")})


def test_silhouette_options_check_what_relates_two_fields():
    with pytest.raises(ValueError, match="n_refined_max must be >= n_refined"):
        VerifyOptions(n_refined=3, n_refined_max=2)
    with pytest.raises(ValueError, match="limits_m must be 0 < lo < hi"):
        RangeOptions(limits_m=(4.0, 1.0))
