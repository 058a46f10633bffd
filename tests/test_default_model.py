"""The shipped default model: it loads, and it beats no filtering on a small unseen scene."""

import pytest

from core import evaluation
from core.network import load_checkpoint
from core.pipeline import DEFAULT_MODEL

pytestmark = pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="no default model shipped")


def test_default_model_loads_with_its_card():
    loaded = load_checkpoint(DEFAULT_MODEL)
    assert loaded.architecture["input_size"] == 204 and loaded.architecture["output_size"] == 20
    assert loaded.training["train_seeds"][1] < 1_000_000 <= loaded.training["validation_seeds"][0]
    assert (DEFAULT_MODEL.parent / "MODEL_CARD.md").exists()


def test_default_model_beats_no_filtering_on_a_small_scene(tmp_path, capsys):
    """The demo's scene type at 30 m (seed outside training and validation)."""
    from app.cli import main

    assert main(["demo", "--out", str(tmp_path), "--size", "30", "--seed", "2000003", "-q"]) == 0
    table = capsys.readouterr().out.strip().splitlines()[2:]
    order = [row.split("|")[1].strip() for row in table]
    assert order[0].startswith("U-Net")
    assert order.index("w/o filtering") > order.index(order[0])
    metrics = {row.split("|")[1].strip(): row.split("|")[2:5] for row in table}
    rmse, determined, outliers = (float(v) for v in metrics[order[0]])
    assert rmse < 8 and outliers <= 1
    assert evaluation.TABLE_HEADER[0] == "Method and Parameters"
