"""benchmarks/learning_curve.py: budgets parse to the network they name, and its table
orders UNet widths and the MLP without comparing an int to a string."""

import argparse
import json

import pytest

from tests.benchmark_scripts import load_benchmark


def _module():
    return load_benchmark("learning_curve")


def test_budgets_name_their_network():
    lc = _module()
    assert lc.parse_budget("64x128:cosine:2000") == ((64, 128), "cosine", 2000)
    assert lc.parse_budget("mlp:constant:500") == (("mlp",), "constant", 500)
    assert lc.net_config((64, 128)).kind == "unet" and lc.net_config((64, 128)).down_dims == (64, 128)
    assert lc.net_config(("mlp",)).kind == "mlp"
    for bad in ("64x128:cosine", "mlpx2:cosine:100", "64x128:cosine:many"):
        with pytest.raises(argparse.ArgumentTypeError, match="mlp:SCHEDULE:STEPS"):
            lc.parse_budget(bad)


def _row(task, width, steps, success):
    stream = dict(skill=0, frame="obj", train_s=1.0, held_out=dict(pos_mm=10.0, rot_deg=1.0),
                  train_demos=dict(pos_mm=5.0, rot_deg=1.0))
    return dict(task=task, width=width, schedule="cosine", steps=steps, episodes=20, successes=int(20 * success),
                success=success, ci=[0.0, 1.0], streams=[stream])


def test_markdown_orders_unets_before_the_mlp(tmp_path, capsys):
    lc = _module()
    rows = [_row("PickCube", ["mlp"], 2000, 0.75), _row("PickCube", [64, 128], 2000, 0.6),
            _row("PickCube", [32, 64], 2000, 0.55), _row("StackCube", [32, 64], 2000, 0.75)]
    path = tmp_path / "curve.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    lc.markdown(path)
    lines = capsys.readouterr().out.splitlines()[2:]
    assert [line.split(" | ")[0] for line in lines] == ["| 32x64", "| 64x128", "| mlp"]
    assert lines[0].endswith("| 0.65 | 10.0 |")  # both tasks measured: no star
    assert lines[2].endswith("| 0.75 * | 10.0 * |")  # StackCube not measured for the MLP
    lc.summary(path)
    assert "mlp" in capsys.readouterr().out
