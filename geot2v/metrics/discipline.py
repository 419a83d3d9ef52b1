"""The deformation-discipline warning of one profile (Sec. 3.2): "high deformation together with a
large static reconstruction gap is an outlier-level warning that the clip may require nonphysical
time-varying geometry".

The profile's flag uses fixed thresholds stated per preset (:class:`DisciplineConfig`, data, in the
preset's config hash): an active clip whose deformation energy and static-vs-flexible gap both reach
them. The ``smoke`` preset's are the largest E_deform and Delta_stat of the calibration split's
active public-real runs (``reports/controlbench/calibration-cpu/v3_panel.parquet``, 11 clips,
``smoke:camera=colmap``): more deformation *and* more gap than any real static acquisition
calibrated on. On the validation split (``reports/controlbench/estimated-cpu/``) they flag 0 of 71
active public-real runs. A preset without calibrated thresholds (``paper``, ``offline``: their scale
and distance differ) keeps infinite ones and never raises the flag; the report's panel-relative
warning (:func:`geot2v.report.aggregate.discipline_flags`, the panel's 90 % quantiles) applies to
every panel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from geot2v.config import RESULT

FLAG = "deformation_discipline"


@dataclass(frozen=True)
class DisciplineConfig:
    """Thresholds of the profile's deformation-discipline flag (infinite: not calibrated, never
    raised)."""

    e_deform: float = math.inf
    sf_gap: float = math.inf

    HASHED: ClassVar[dict] = {"e_deform": RESULT, "sf_gap": RESULT}  # geot2v.config


#: ``smoke`` (DSSIM at 64^2, 240 iterations): the calibration split's largest, rounded up
SMOKE_DISCIPLINE = DisciplineConfig(e_deform=0.058, sf_gap=0.006)


def discipline_warning(active: bool, e_deform: float, sf_gap: float, cfg: DisciplineConfig) -> bool:
    """Whether an active clip needs, as an outlier, time-varying geometry: both numbers at their
    thresholds.

    >>> s = SMOKE_DISCIPLINE
    >>> discipline_warning(True, 0.2, 0.01, s), discipline_warning(True, 0.2, 0.001, s)
    (True, False)
    >>> d = DisciplineConfig()
    >>> discipline_warning(False, 9.0, 9.0, s), discipline_warning(True, 9.0, 9.0, d)
    (False, False)
    """
    return bool(active) and e_deform >= cfg.e_deform and sf_gap >= cfg.sf_gap  # NaN compares False
