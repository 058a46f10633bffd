"""Numeric parameters refuse bools: ``True`` is the integer 1 to Python, never a value here."""

import pytest

from core.atin import ATINParams
from core.config import PipelineConfig, is_count, is_number
from core.csf import CSFParams
from core.displacement import check_ulim
from core.errors import ParameterError
from core.evaluation import EvaluationConfig
from core.postfilter import IQRParams
from core.smrf import SMRFParams
from core.targets import TargetConfig
from core.tiling import Tiling
from core.training import TrainingConfig


def test_numbers_and_counts_exclude_bools():
    assert is_number(1) and is_number(0.5) and not is_number(True) and not is_number("1")
    assert is_count(3) and not is_count(3.0) and not is_count(False)


@pytest.mark.parametrize("make", [
    lambda v: PipelineConfig(cell_size=v),
    lambda v: PipelineConfig(ulim=v),
    lambda v: check_ulim(v),
    lambda v: Tiling(tile_size=v),
    lambda v: Tiling(halo=v),
    lambda v: TargetConfig(tile_size=v),
    lambda v: TargetConfig(max_point_gap=v),
    lambda v: EvaluationConfig(outlier_limit=v),
    lambda v: IQRParams(window=v),
    lambda v: IQRParams(min_nodes=v),
    lambda v: SMRFParams(slope=v),
    lambda v: CSFParams(cloth_resolution=v),
    lambda v: CSFParams(iterations=v),
    lambda v: ATINParams(max_angle_deg=v),
    lambda v: ATINParams(max_iterations=v),
    lambda v: TrainingConfig(learning_rate=v),
    lambda v: TrainingConfig(batch_size=v),
], ids=["cell_size", "ulim", "check_ulim", "tile_size", "halo", "target_tile", "point_gap",
        "outlier_limit", "iqr_window", "iqr_min_nodes", "smrf_slope", "csf_resolution",
        "csf_iterations", "atin_angle", "atin_iterations", "learning_rate", "batch_size"])
def test_a_bool_is_refused_naming_the_value(make):
    with pytest.raises(ParameterError, match="True"):
        make(True)
