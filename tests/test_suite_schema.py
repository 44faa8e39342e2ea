"""Suite files: validation errors a user can act on, grids, extends, and content keys."""

import json
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from msgbench.cli import app
from msgbench.suite import SuiteError, load_suite
from msgbench.suite.plan import make_plan
from msgbench.suite.schema import Method

GOOD = """\
name: t
tasks: [PickCube]
demos: [5]
methods:
  - object_frame
  - msg:ensemble:exponential
"""


def write(tmp_path: Path, text: str, name: str = "s.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


# (suite text, substrings the message must hold: the field, the line, what is allowed)
MALFORMED = {
    "unknown task": (GOOD.replace("[PickCube]", "[PickCub]"),
                     ["s.yaml:2:", "tasks[0].name", "unknown task 'PickCub'", "StackCube"]),
    "unknown weighting": (GOOD.replace("msg:ensemble:exponential", "msg:ensemble:expo"),
                          ["s.yaml:6:", "methods[1].weighting", "'exponential'", "got 'expo'"]),
    "unknown composer in a grid": (GOOD + "  - grid: {composer: [ensemble, flw], weighting: [linear]}\n",
                                   ["s.yaml:7:", "methods[2].grid.composer", "'mcmc'", "got 'flw'"]),
    "wrong type": (GOOD + "  - {composer: mcmc, weighting: linear, mcmc_steps: many}\n",
                   ["s.yaml:7:", "methods[2].mcmc_steps", "valid integer", "got 'many'"]),
    "zero particles": (GOOD + "  - {composer: flow, weighting: particle_2d, particles: 0}\n",
                       ["methods[2].particles", "greater than or equal to 1", "got 0"]),
    "one particle for a particle weighting": (
        GOOD + "  - {composer: flow, weighting: particle_6d, particles: 1}\n",
        ["methods[2]", "needs particles >= 2"]),
    "zero demos": (GOOD.replace("[5]", "[0]"), ["s.yaml:3:", "demos", "must be >= 1"]),
    "name outside results": (GOOD.replace("name: t", "name: ../x"),
                             ["s.yaml:1:", "name", "plain folder name", "'../x'"]),
    "unknown field": (GOOD + "eval: {episodes: 3, episdoes: 4}\n",
                      ["s.yaml:7:", "eval.episdoes", "unknown option 'episdoes' (did you mean episodes?)",
                       "the options here are: episodes, split, exec_horizon"]),
    "zero episodes": (GOOD + "eval: {episodes: 0}\n", ["eval.episodes", "greater than or equal to 1"]),
    "baseline and composer": (GOOD + "  - {baseline: global, composer: flow, weighting: linear}\n",
                              ["methods[2]", "either a baseline or an MSG composition"]),
    "unknown baseline": (GOOD.replace("- object_frame", "- objectframe"),
                         ["methods[0].baseline", "'object_frame'", "got 'objectframe'"]),
    "composer without weighting": (GOOD + "  - {composer: flow}\n", ["methods[2]", "needs a weighting"]),
    "a renamed option": (GOOD + "  - {composer: flow, weighting: linear, ode_steps: 5}\n",
                         ["s.yaml:7:", "methods[2].ode_steps", "now called steps", "steps: 5"]),
    "the old name of frame_source": (GOOD + "  - {baseline: object_frame, frames: sift}\n",
                                     ["s.yaml:7:", "methods[2].frames", "now called frame_source",
                                      "frame_source: sift"]),
    "the old name of eval.frame_rule": (GOOD + "eval: {frames: every_chunk}\n",
                                        ["s.yaml:7:", "eval.frames", "now called frame_rule",
                                         "frame_rule: every_chunk"]),
    "same method twice": (GOOD + "  - {composer: ensemble, weighting: exponential}\n",
                          ["same options", "msg:ensemble:exponential"]),
    "missing methods": ("name: t\ntasks: [PickCube]\ndemos: [5]\n", ["methods", "Field required"]),
    "negative seed": (GOOD + "seeds: [-1]\n", ["seeds", "must be >= 0"]),
    "not yaml": ("name: [t\n", ["s.yaml:", "not valid YAML"]),
    "unknown variation option": (GOOD + "variations: {default: {}, odd: {clutterr: 3}}\n",
                                 ["variations", "variation 'odd'", "clutter"]),
    "unknown frame source": (GOOD + "  - {baseline: global, frame_source: orb}\n",
                             ["methods[2].frame_source", "'sift'"]),
    "not a mapping": ("- a\n- b\n", ["a suite is a mapping"]),
    "a key given twice": (GOOD + "demos: [3]\n", ["s.yaml:7:", "demos: given twice", "first on line 3"]),
    "a nested key given twice": (GOOD + "eval: {episodes: 3,\n  episodes: 4}\n",
                                 ["s.yaml:8:", "eval.episodes: given twice", "first on line 7"]),
    "demo seeds overlap the evaluation seeds": (
        GOOD.replace("[5]", "[20]") + "demo_seed: 9990\n",
        ["s.yaml:7:", "demo_seed", "9990..10049", "overlaps the test seeds 10000..10029", "demo_seed <= 9940"]),
    "demo seeds overlap the validation seeds": (
        GOOD + "demo_seed: 5002\neval: {split: val, episodes: 5}\n", ["demo_seed", "val seeds 5000..5004"]),
    "exec_horizon above the model horizon": (
        GOOD + "model: {horizon: 8}\neval: {exec_horizon: 9}\n",
        ["s.yaml:8:", "eval.exec_horizon", "model predicts 8", "at most 8"]),
    "a joint controller": (
        GOOD.replace("[PickCube]", "[{name: PickCube, env_kwargs: {control_mode: pd_joint_pos}}]"),
        ["s.yaml:2:", "tasks[0].env_kwargs.control_mode", "must be 'pd_ee_pose'", "'pd_joint_pos'"]),
    "another obs mode": (
        GOOD.replace("[PickCube]", "[PickCube, {name: StackCube, env_kwargs: {obs_mode: rgbd}}]"),
        ["tasks[1].env_kwargs.obs_mode", "must be 'state'", "'rgbd'"]),
    "another robot": (
        GOOD.replace("tasks: [PickCube]", "tasks:\n  - name: PickCube\n    env_kwargs:\n      robot_uids: fetch"),
        ["s.yaml:5:", "tasks[0].env_kwargs.robot_uids", "must be 'panda'", "Panda"]),
    "a step budget in env_kwargs": (
        GOOD.replace("[PickCube]", "[{name: PickCube, env_kwargs: {max_episode_steps: 10}}]"),
        ["tasks[0].env_kwargs.max_episode_steps", "msgbench sets max_episode_steps itself", "eval.max_steps"]),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_suite_names_file_line_and_field(tmp_path, case):
    text, expected = MALFORMED[case]
    path = write(tmp_path, text)
    with pytest.raises(SuiteError) as e:
        load_suite(path)
    msg = str(e.value)
    assert str(path) in msg
    for part in expected:
        assert part in msg, f"{case}: {part!r} not in {msg!r}"


def test_validate_exits_2_without_traceback(tmp_path):
    path = write(tmp_path, MALFORMED["unknown weighting"][0])
    result = CliRunner().invoke(app, ["validate", str(path)])
    assert result.exit_code == 2
    out = result.output + (result.stderr if result.stderr_bytes is not None else "")
    assert "methods[1].weighting" in out and "Traceback" not in out


UNREADABLE = {
    "not UTF-8": (lambda p: p.write_bytes(GOOD.encode() + b"description: caf\xe9\n"),
                  [":7:", "not UTF-8 text (byte 0xe9 at column 17)", "save the file as UTF-8"]),
    "a folder": (lambda p: p.mkdir(), ["is a folder, not a suite file"]),
    "over 1 MB": (lambda p: p.write_text(GOOD + "description: " + "x" * (1 << 20) + "\n"),
                  ["bytes; a suite file is at most 1048576 bytes (1 MB)"]),
}


@pytest.mark.parametrize("case", list(UNREADABLE))
@pytest.mark.parametrize("via_extends", [False, True])
def test_unreadable_suite_files_exit_2_with_the_file(tmp_path, case, via_extends):
    make, expected = UNREADABLE[case]
    bad = tmp_path / "bad.yaml"
    make(bad)
    path = write(tmp_path, "extends: bad.yaml\nname: c\n", "c.yaml") if via_extends else bad
    result = CliRunner().invoke(app, ["validate", str(path)])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and str(bad) in result.output
    for part in expected:
        assert part in result.output, f"{case}: {part!r} not in {result.output!r}"


@pytest.mark.parametrize("cuda", [False, True])
def test_physx_cuda_needs_cuda(tmp_path, monkeypatch, cuda):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    path = write(tmp_path, GOOD.replace("[PickCube]", "[{name: PickCube, env_kwargs: {sim_backend: physx_cuda}}]"))
    result = CliRunner().invoke(app, ["validate", str(path), "--json", "--results", str(tmp_path / "r")])
    if cuda:
        assert result.exit_code == 0, result.output
    else:
        assert result.exit_code == 2 and "Traceback" not in result.output
        assert "s.yaml:2: tasks[0].env_kwargs.sim_backend" in result.output and "no CUDA device" in result.output
    ok = write(tmp_path, GOOD.replace("[PickCube]", "[{name: PickCube, env_kwargs: {sim_backend: physx_cpu}}]"),
               "ok.yaml")
    assert load_suite(ok).tasks[0].env_kwargs == {"sim_backend": "physx_cpu"}


def test_validate_json_counts(tmp_path):
    path = write(tmp_path, GOOD + "seeds: [0, 1]\neval: {episodes: 3}\n")
    result = CliRunner().invoke(app, ["validate", str(path), "--json", "--results", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    got = json.loads(result.stdout)
    assert set(got) == {"cells", "streams_to_train", "episodes", "estimate_s", "not_measured", "lower_bound",
                        "left_out", "stages_s", "floor_s", "floors_s", "ratios", "floor_not_measured",
                        "evaluation_parts_s", "notes", "core_share", "own_cores_s", "workers", "measured"}
    assert got["cells"] == 4 and got["episodes"] == 12
    # object_frame's two streams are MSG streams: 4 per seed, 2 seeds (the test cache is empty)
    assert got["streams_to_train"] <= 8


def test_extends_merges_and_overrides(tmp_path):
    write(tmp_path, GOOD + "eval: {episodes: 7, max_steps: 50}\ntrain: {steps: 100}\n", "base.yaml")
    child = write(tmp_path, "extends: base.yaml\nname: child\neval: {episodes: 3}\ndemos: [5, 10]\n", "c.yaml")
    s = load_suite(child)
    assert s.name == "child" and s.demos == [5, 10]
    assert s.eval.episodes == 3 and s.eval.max_steps == 50  # mappings merge, scalars replace
    assert s.train.steps == 100 and [m.label() for m in s.methods] == ["object_frame", "msg:ensemble:exponential"]


def test_extends_cycle_is_an_error(tmp_path):
    write(tmp_path, "extends: b.yaml\n" + GOOD, "a.yaml")
    write(tmp_path, "extends: a.yaml\n" + GOOD, "b.yaml")
    with pytest.raises(SuiteError, match="extends itself"):
        load_suite(tmp_path / "a.yaml")


def test_shipped_suites_expand_to_the_paper_tables():
    ablation = make_plan(load_suite("suites/ablation.yaml"))
    grid = [m for m in ablation.suite.methods if m.is_msg and m.prior == "pose" and m.condition
            and m.sample_matching and m.composer in ("ensemble", "flow", "mcmc")]
    assert len(grid) == 24  # Tab. II: 3 composers x 8 weightings
    assert len(ablation.suite.methods) == 66 and len(ablation.cells) == 5 * 3 * 66
    main = make_plan(load_suite("suites/main.yaml"))
    assert len(main.cells) == 11 * 3 * 7
    for name in ("smoke", "ci", "scaling"):
        assert make_plan(load_suite(f"suites/{name}.yaml")).cells


def test_a_method_builds_the_compose_config_with_the_same_names_and_defaults():
    from msgbench.compose.config import CORRECTOR_STEPS, DEFAULT_PARTICLES, ComposeConfig
    from msgbench.policy.flow import STEPS
    from msgbench.policy.stream import StreamConfig
    from msgbench.suite.plan import stream_config

    suite = load_suite(write(Path(pytest.importorskip("tempfile").mkdtemp()), GOOD
                             + "  - {composer: mcmc, weighting: logvar_2d, steps: 4, mcmc_steps: 2, eta: 0.1, "
                               "sample_matching: false}\n"
                             + "  - {composer: flow, weighting: particle_2d, condition: false}\n"))
    plain, mcmc, particle = (m.compose_config() for m in suite.methods[1:])
    assert plain == ComposeConfig("ensemble", weighting="exponential")  # every default is ComposeConfig's
    assert mcmc == ComposeConfig("mcmc", weighting="logvar_2d", steps=4, mcmc_steps=2, eta=0.1, sample_matching=False)
    assert particle.particles == DEFAULT_PARTICLES and plain.particles == 1
    assert stream_config(suite, suite.methods[3]).condition is False
    assert stream_config(suite, suite.methods[1]).condition is StreamConfig().condition
    for option in ("sample_matching", "mcmc_steps", "eta", "normalise_weights"):  # one name, one default
        assert getattr(suite.methods[1], option) == getattr(ComposeConfig(), option), option
    assert suite.methods[1].resolved_steps == ComposeConfig("ensemble").steps == STEPS
    assert Method(composer="mcmc", weighting="linear").resolved_steps == ComposeConfig("mcmc").steps == CORRECTOR_STEPS
    with pytest.raises(ValueError, match="composes nothing"):
        suite.methods[0].compose_config()


def test_tab2_variants_share_each_stream():
    """The 24 method variants of Tab. II on one (task, demos, seed) need each stream once."""
    text = GOOD.replace("  - object_frame\n  - msg:ensemble:exponential\n", "") + textwrap.dedent("""\
          - grid:
              composer: [ensemble, flow, mcmc]
              weighting: [constant, threshold, linear, exponential, logvar_6d, logvar_2d, particle_6d, particle_2d]
          - object_frame
          - start_frame
        """)
    s = load_suite(write(Path(pytest.importorskip("tempfile").mkdtemp()), text))
    plan = make_plan(s)
    assert len(plan.cells) == 26
    assert len(plan.stream_jobs) == 4  # PickCube: (EE, cube) and (cube, goal)
    used = {j.id for c in plan.cells for skill in c.streams for j in skill}
    assert used == set(plan.stream_jobs)


def _one(text: str, tmp_path: Path, **kw):
    return make_plan(load_suite(write(tmp_path, text), kw or None)).cells


def test_cell_keys_are_stable_and_sensitive_to_exactly_their_options(tmp_path):
    base = GOOD + "  - {composer: flow, weighting: linear, name: mine}\n"
    a = _one(base, tmp_path)
    assert [c.key for c in a] == [c.key for c in _one(base, tmp_path)]  # stable
    # a label or traces change nothing
    renamed = _one(base.replace("name: mine", "name: other") + "traces: {episodes: 3}\n", tmp_path)
    assert [c.key for c in renamed] == [c.key for c in a]
    # episodes, split, seeds, demo count and composition options each change the cell
    for change in ("eval: {episodes: 9}\n", "eval: {split: val}\n", "seeds: [3]\n"):
        assert {c.key for c in _one(base + change, tmp_path)}.isdisjoint({c.key for c in a}), change
    odes = _one(base.replace("name: mine", "name: mine, steps: 7"), tmp_path)
    assert odes[2].key != a[2].key and odes[0].key == a[0].key


def test_a_default_written_out_and_options_a_method_never_reads_change_no_key(tmp_path):
    from msgbench.compose.config import CORRECTOR_STEPS
    from msgbench.policy.flow import STEPS

    def key(method: str) -> str:
        return _one(GOOD + f"  - {method}\n", tmp_path)[2].key

    flow, mcmc = "{composer: flow, weighting: linear", "{composer: mcmc, weighting: linear"
    assert key(flow + "}") == key(flow + f", steps: {STEPS}}}") != key(flow + f", steps: {STEPS + 1}}}")
    assert key(mcmc + "}") == key(mcmc + f", steps: {CORRECTOR_STEPS}}}") != key(mcmc + f", steps: {STEPS}}}")
    # flow reads neither eta nor mcmc_steps, a baseline no composition option; mcmc reads both
    assert key(flow + "}") == key(flow + ", eta: 0.5, mcmc_steps: 7}")
    assert key("{baseline: acpl}") == key("{baseline: acpl, eta: 0.5, sample_matching: false}")
    assert key(mcmc + "}") != key(mcmc + ", eta: 0.5}") != key(mcmc + ", eta: 0.5, mcmc_steps: 7}")
    matched = "{composer: mcmc_matched_steps, weighting: linear"
    assert key(matched + "}") == key(matched + ", eta: 0.5}") != key(matched + ", mcmc_steps: 7}")


def test_stream_keys_change_with_training_options_only(tmp_path):
    def streams(text):
        return {j.id: j for j in make_plan(load_suite(write(tmp_path, text))).stream_jobs.values()}

    base = streams(GOOD)
    composition = streams(GOOD + "  - {composer: mcmc, weighting: particle_2d, particles: 4, steps: 3}\n")
    assert set(composition) == set(base)  # composition options train nothing new
    for change in ("train: {steps: 10}\n", "demos: [6]\n", "seeds: [1]\n", "model: {horizon: 8}\n"):
        assert set(streams(GOOD.replace("demos: [5]\n", "") + ("" if "demos" in change else "demos: [5]\n")
                           + change)).isdisjoint(base), change
    prior = streams(GOOD + "  - {composer: flow, weighting: linear, prior: standard}\n")
    assert len(set(prior) - set(base)) == 4  # the prior ablation trains its own streams


def test_plan_stream_paths_are_the_stream_cache_paths(tmp_path):
    """A stream trained by `msgbench train` or a benchmark is the same file a suite uses."""
    from msgbench.data.demos import DemoSet
    from msgbench.policy.store import stream_path

    plan = make_plan(load_suite(write(tmp_path, GOOD)))
    job = next(iter(plan.stream_jobs.values()))
    fake = DemoSet(task="PickCube", key=job.demos.key, path=tmp_path, demos=[], meta={})
    assert job.path(None, tmp_path) == stream_path(fake, job.choice, job.cfg, job.train, tmp_path)


def test_variations_and_keypoint_frames_make_their_own_cells(tmp_path):
    text = GOOD + "  - {baseline: object_frame, frame_source: sift}\nvariations: {default: {}, clutter: {clutter: 2}}\n"
    cells = _one(text, tmp_path)
    assert len(cells) == 3 * 2 and len({c.key for c in cells}) == 6
    base = {c.key for c in _one(GOOD, tmp_path)}
    default = {c.key for c in cells if c.variation == "default" and c.method.frame_source == "sim"}
    assert default == base  # a default scene and ground-truth frames keep the earlier keys
    sift = [c for c in cells if c.method.frame_source == "sift"]
    assert sift[0].method.label() == "object_frame+frame_source=sift"
    assert {s.id for c in sift for k in c.streams for s in k} <= {s.id for c in cells if c.method.frame_source == "sim"
                                                                  for k in c.streams for s in k}


def test_dino_weights_is_a_perception_option_that_only_keypoint_cells_key_on(tmp_path):
    text = GOOD + "  - {baseline: object_frame, frame_source: dino}\n"
    cells = _one(text, tmp_path)
    dino = [c for c in cells if c.method.frame_source == "dino"]
    assert "dino_weights" not in dino[0].perception  # unset: the keys it came after hold
    named = _one(text + "perception: {dino_weights: /models/dinov2-small}\n", tmp_path)
    assert [c for c in named if c.method.frame_source == "dino"][0].perception["dino_weights"] == "/models/dinov2-small"
    changed = {c.key for c in named} ^ {c.key for c in cells}
    assert len(changed) == 2 * len(dino)  # the dino cells, and no others


def test_trace_camera_is_a_trace_option_outside_the_keys(tmp_path):
    plain = _one(GOOD, tmp_path)
    camera = _one(GOOD + "traces: {episodes: 1, camera: true}\n", tmp_path)
    assert [c.key for c in camera] == [c.key for c in plain]  # traces change no result
    assert all(c.trace_camera and c.trace_episodes == 1 for c in camera)
    assert not any(c.trace_camera for c in plain)


def test_renamed_options_keep_the_name_their_cells_were_first_keyed_under(tmp_path):
    """frame_source and eval.frame_rule were method option ``frames`` and ``eval.frames``:
    cell keys spell them as before, so every earlier cell keeps its key."""
    text = GOOD + "  - {baseline: object_frame, frame_source: sift}\neval: {frame_rule: every_chunk}\n"
    cells = _one(text, tmp_path)
    sift = cells[2].identity()
    assert sift["method"]["frames"] == "sift" and "frame_source" not in sift["method"]
    assert sift["eval"]["frames"] == "every_chunk" and "frame_rule" not in sift["eval"]
    assert "frames" not in cells[0].identity()["method"]  # the default source stays out, as before
    assert {"episodes", "split", "batch"}.isdisjoint(sift["eval"])


def test_the_worker_rollout_config_is_the_suite_eval_options(tmp_path):
    """A cell carries its EvalOptions; the worker's RolloutConfig takes them, with one default each."""
    from msgbench.tasks.rollout import RolloutConfig

    cell = _one(GOOD, tmp_path)[0]
    cfg, default = cell.eval.rollout_config([5, 9]), RolloutConfig()
    for name in ("exec_horizon", "frame_rule", "max_steps", "stop_on_success"):
        assert getattr(cfg, name) == getattr(default, name), name
    assert cfg.skill_timeouts == [5, 9]
    changed = _one(GOOD + "eval: {frame_rule: every_chunk, stop_on_success: true, skill_timeouts: false, "
                          "exec_horizon: 4}\n", tmp_path)[0].eval.rollout_config([5, 9], record_chunks=True)
    assert (changed.frame_rule, changed.stop_on_success, changed.skill_timeouts, changed.exec_horizon,
            changed.record_chunks) == ("every_chunk", True, None, 4, True)
