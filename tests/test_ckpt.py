"""Checkpoint tools (effiscene.train.ckpt_tools) and `effiscene ckpt average|merge|fork|widen`."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import typer
from typer.testing import CliRunner

from effiscene.errors import InputError, ModelError
from effiscene.train.checkpoint import load_checkpoint, load_nets, load_nets_and_config, save_checkpoint
from effiscene.train.ckpt_tools import (
    average_checkpoints,
    average_state_dicts,
    fork_run,
    merge_checkpoints,
    parse_assignment,
    widen_checkpoint,
)
from effiscene.train.config import default_config
from effiscene.train.stages import StageModel, build_nets


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(**model):
    cfg = default_config(1)
    cfg.data.size, cfg.data.batch, cfg.data.workers = [64, 128], 2, 0
    cfg.model.flow_iters = 1
    cfg.log_every, cfg.val_every, cfg.ckpt_every, cfg.threads = 1, 0, 0, 1
    for k, v in model.items():
        setattr(cfg.model, k, v)
    return cfg.validate()


def _ckpt(path: Path, seed: int, step: int, **model) -> Path:
    torch.manual_seed(seed)
    cfg = _cfg(**model)
    return save_checkpoint(path, nets=build_nets(cfg.model), config=cfg, step=step)


@pytest.fixture()
def app():
    from effiscene.cli.ckpt import register

    a = typer.Typer()
    register(a)
    return a


def test_average_is_the_mean_of_one_network(tmp_path):
    a, b = _ckpt(tmp_path / "a.ckpt", 0, 1), _ckpt(tmp_path / "b.ckpt", 1, 2)
    out = average_checkpoints(tmp_path / "avg.ckpt", "flow", [a, b])
    avg, ca, cb = (load_checkpoint(p) for p in (out, a, b))
    assert "optimizer" not in avg and "rng" not in avg
    assert avg["averaged_from"]["steps"] == [1, 2]
    moved = 0
    for k, v in avg["nets"]["flow"]["state_dict"].items():
        va, vb = ca["nets"]["flow"]["state_dict"][k], cb["nets"]["flow"]["state_dict"][k]
        if v.is_floating_point():
            torch.testing.assert_close(v, (va + vb) / 2, rtol=0, atol=1e-6)
            moved += int(not torch.equal(va, vb))
        else:
            assert torch.equal(v, vb)  # integer counters: the last checkpoint's
    assert moved > 0  # the two differ: the mean is not a copy
    for k, v in avg["nets"]["depth"]["state_dict"].items():  # other networks: the last one's
        assert torch.equal(v, cb["nets"]["depth"]["state_dict"][k])
    loaded = load_nets(avg)["flow"].state_dict()  # the averaged weights are what a loader gets
    assert all(torch.equal(loaded[k], v) for k, v in avg["nets"]["flow"]["state_dict"].items())
    other = _ckpt(tmp_path / "c.ckpt", 2, 3, flow_preset="full")
    with pytest.raises(ModelError, match="different architectures"):
        average_checkpoints(tmp_path / "x.ckpt", "flow", [a, other])
    with pytest.raises(InputError, match="unknown network"):
        average_checkpoints(tmp_path / "x.ckpt", "flw", [a, b])
    assert not (tmp_path / "x.ckpt").exists()


def test_average_state_dicts_means_floats_keeps_ints_and_refuses_other_shapes():
    a = {"w": torch.tensor([1.0, 2.0]), "n": torch.tensor(3)}
    b = {"w": torch.tensor([2.0, 6.0]), "n": torch.tensor(7)}
    avg = average_state_dicts([a, b])
    assert torch.equal(avg["w"], torch.tensor([1.5, 4.0])) and avg["w"].dtype == torch.float32
    assert int(avg["n"]) == 7
    with pytest.raises(ModelError, match="flow: the checkpoints hold different architectures"):
        average_state_dicts([a, {"w": torch.zeros(3), "n": torch.tensor(1)}], name="flow")


def test_merge_takes_the_named_network_and_its_config_from_the_other(tmp_path):
    a = _ckpt(tmp_path / "a.ckpt", 0, 3)
    b = _ckpt(tmp_path / "b.ckpt", 1, 5, depth_kind="volume", depth_max_disp=16, rfm_evidence_tau=0.03)
    out = merge_checkpoints(a, {"depth": b}, tmp_path / "m.ckpt")
    m, ca, cb = (load_checkpoint(p) for p in (out, a, b))
    assert m["config"]["model"]["depth_kind"] == "volume" and m["config"]["model"]["depth_max_disp"] == 16
    assert m["config"]["model"]["rfm_evidence_tau"] == 0.0  # rfm was not taken: the base's rule
    assert "optimizer" not in m and m["merged_from"]["depth"] == str(b)
    nets = load_nets(m)
    for k, v in nets["depth"].state_dict().items():
        assert torch.equal(v, cb["nets"]["depth"]["state_dict"][k])
    for k, v in nets["flow"].state_dict().items():
        assert torch.equal(v, ca["nets"]["flow"]["state_dict"][k])
    with pytest.raises(InputError, match="unknown network"):
        merge_checkpoints(a, {"nope": b}, tmp_path / "x.ckpt")
    assert not (tmp_path / "x.ckpt").exists()


def test_merging_a_posenet_into_a_pnp_checkpoint_keeps_pnp(tmp_path):
    """The PoseNet's architecture travels with its weights; the base's choice of PnP stays."""
    a = _ckpt(tmp_path / "a.ckpt", 0, 3)
    torch.manual_seed(1)
    cfg = _cfg(pose="posenet", pose_arch="stack")
    nets = build_nets(cfg.model)
    b = save_checkpoint(tmp_path / "b.ckpt", nets=nets, config=cfg, step=7)
    out = merge_checkpoints(a, {"pose": b}, tmp_path / "m.ckpt")
    m = load_checkpoint(out)
    assert m["config"]["model"]["pose"] == "pnp" and m["config"]["model"]["pose_arch"] == "stack"
    mcfg, mnets = load_nets_and_config(m)
    assert mcfg.model.pose == "pnp" and mnets["pose"].arch == "stack"
    for k, v in mnets["pose"].state_dict().items():
        assert torch.equal(v, nets["pose"].state_dict()[k])
    assert StageModel(mcfg, nets=mnets).pose is None


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A two-step stage-1 run (with optimizer state) on four generated scenes."""
    from effiscene.synth import write_kitti2015
    from effiscene.train.trainer import train

    root = tmp_path_factory.mktemp("ckpt")
    write_kitti2015(root / "scenes", 4, seed=3, size=(80, 160))
    cfg = _cfg()
    cfg.data.root, cfg.steps = str(root / "scenes"), 2
    train(cfg, root / "src")
    return root / "src"


def test_fork_changes_a_key_keeps_the_optimizer_state_and_resumes(run_dir, tmp_path):
    from effiscene.train.config import config_from_dict
    from effiscene.train.trainer import read_log, train

    out = fork_run(run_dir, tmp_path / "dst", ["loss.lambda_d=0", "val_every=0"])
    ck, src = load_checkpoint(out), load_checkpoint(run_dir / "last.ckpt")
    assert ck["config"]["loss"]["lambda_d"] == 0 and ck["step"] == 2 and ck["forked_from"]["step"] == 2
    assert ck["optimizer"]["state"] and len(ck["optimizer"]["state"]) == len(src["optimizer"]["state"])
    assert torch.equal(
        next(iter(ck["optimizer"]["state"].values()))["exp_avg"], next(iter(src["optimizer"]["state"].values()))["exp_avg"]
    )
    assert "lambda_d = 0" in (tmp_path / "dst" / "config.toml").read_text()
    cfg = config_from_dict(ck["config"])
    cfg.steps = 3
    train(cfg, tmp_path / "dst", resume=True)
    log = read_log(tmp_path / "dst" / "log.jsonl")
    assert [r["step"] for r in log] == [1, 2, 3] and "L_d" in log[1] and "L_d" not in log[2]
    for bad, match in ((["loss.no_such=1"], "not a key"), (["stage=7"], "stage"), (["loss.lambda_d=fast"], "TOML")):
        with pytest.raises(InputError, match=match):
            fork_run(run_dir, tmp_path / "bad", bad)
        assert not (tmp_path / "bad").exists() and not (tmp_path / "bad.partial").exists()
    with pytest.raises(InputError, match="exists"):
        fork_run(run_dir, tmp_path / "dst", ["loss.lambda_d=0"])
    # a run saved before a config key existed can still be forked with that key set
    old_run = tmp_path / "old"
    old_run.mkdir()
    src["config"]["data"].pop("still_pairs")
    torch.save(src, old_run / "last.ckpt")
    forked = load_checkpoint(fork_run(old_run, tmp_path / "old_fork", ["data.still_pairs=0.1"]))
    assert forked["config"]["data"]["still_pairs"] == 0.1


def test_parse_assignment_reads_toml_values():
    assert parse_assignment("loss.lambda_d=0") == (["loss", "lambda_d"], 0)
    assert parse_assignment('data.root="a=b"') == (["data", "root"], "a=b")
    assert parse_assignment("train_only=[\"flow\"]") == (["train_only"], ["flow"])
    with pytest.raises(InputError, match="KEY=VALUE"):
        parse_assignment("lambda_d")


def test_cli_average_merge_fork_with_exit_codes(app, run_dir, tmp_path):
    a, b = _ckpt(tmp_path / "a.ckpt", 0, 1), _ckpt(tmp_path / "b.ckpt", 1, 2)
    r = CliRunner()
    res = r.invoke(app, ["ckpt", "average", str(tmp_path / "avg.ckpt"), "flow", str(a), str(b)])
    assert res.exit_code == 0, res.output
    assert load_checkpoint(tmp_path / "avg.ckpt")["averaged_from"]["steps"] == [1, 2]
    res = r.invoke(app, ["ckpt", "merge", str(tmp_path / "m.ckpt"), str(a), f"flow={tmp_path / 'avg.ckpt'}"])
    assert res.exit_code == 0, res.output
    m = load_checkpoint(tmp_path / "m.ckpt")
    avg = load_checkpoint(tmp_path / "avg.ckpt")
    k = next(iter(m["nets"]["flow"]["state_dict"]))
    assert torch.equal(m["nets"]["flow"]["state_dict"][k], avg["nets"]["flow"]["state_dict"][k])
    res = r.invoke(app, ["ckpt", "fork", str(run_dir), str(tmp_path / "f"), "loss.lambda_d=0"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "f" / "last.ckpt").is_file()
    # bad input: exit code 2, one line naming the problem; nothing written
    for args, what in (
        (["ckpt", "merge", str(tmp_path / "x.ckpt"), str(a), "flow"], "NET=CKPT"),
        (["ckpt", "merge", str(tmp_path / "x.ckpt"), str(a), f"flw={b}"], "unknown network"),
        (["ckpt", "average", str(tmp_path / "x.ckpt"), "flow", str(a)], "at least 2"),
        (["ckpt", "average", str(tmp_path / "x.ckpt"), "flow", str(a), str(tmp_path / "missing.ckpt")], "no such file"),
        (["ckpt", "fork", str(run_dir), str(tmp_path / "f"), "loss.lambda_d=0"], "exists"),
    ):
        res = r.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert what in res.output, (what, res.output)
    assert not (tmp_path / "x.ckpt").exists()
    res = r.invoke(app, ["ckpt", "--help"])
    assert res.exit_code == 0 and all(c in res.output for c in ("average", "merge", "fork"))


def test_load_nets_and_config_is_the_one_builder(tmp_path):
    """The checkpoint's weights reach the networks; flow_iters, the pose switch and missing nets."""
    from effiscene.train.checkpoint import load_nets, load_nets_and_config

    path = _ckpt(tmp_path / "a.ckpt", 0, 1)
    cfg, nets = load_nets_and_config(path, flow_iters=3)
    assert cfg.model.flow_iters == 3 and nets["flow"].iters == 3 and not nets["flow"].training
    ck = load_checkpoint(path)
    for k, v in nets["depth"].state_dict().items():
        assert torch.equal(v, ck["nets"]["depth"]["state_dict"][k])
    del ck["nets"]["rfm"]
    with pytest.raises(ModelError, match="no weights for rfm"):
        load_nets_and_config(ck)
    assert set(load_nets(ck, require=("flow",))) == {"flow", "depth"}
    pwc = _ckpt(tmp_path / "p.ckpt", 0, 1, flow_kind="pwc")
    with pytest.raises(ModelError, match="RAFT"):
        load_nets_and_config(pwc, flow_iters=2)
    torch.manual_seed(0)
    cfg2 = _cfg(pose="posenet")
    ck2 = {"format": "effiscene-train", "config": {**cfg2.to_dict(), "model": {**cfg2.to_dict()["model"], "pose": "pnp"}},
           "nets": {n: {"state_dict": m.state_dict()} for n, m in build_nets(cfg2.model).items()}}
    cfg3, nets3 = load_nets_and_config(ck2)  # PoseNet weights build the -dnn variant's network
    assert cfg3.model.pose == "pnp" and "pose" in nets3  # ... and the recorded choice stands
    assert StageModel(cfg3, nets=nets3).pose is None  # a PnP model does not pose by PoseNet


def test_shipped_checkpoint_loads_with_its_flat_config():
    """models/weights.pt (flat model.* keys, written before the declarations) loads, and its
    config survives a TOML round trip; the RfM layer carries the recorded evidence rule."""
    import tomllib

    from effiscene.train.checkpoint import load_nets_and_config
    from effiscene.train.config import config_from_dict, config_to_toml

    path = Path(__file__).resolve().parents[1] / "models" / "weights.pt"
    ck = load_checkpoint(path)
    cfg, nets = load_nets_and_config(ck)
    assert {"flow", "depth", "rfm"} <= set(nets)
    saved = ck["config"]["model"]
    for key, value in saved.items():
        assert getattr(cfg.model, key) == value, key
    assert nets["rfm"].evidence_tau == saved["rfm_evidence_tau"] > 0
    assert nets["rfm"].alpha == saved["rfm_alpha"]
    assert config_from_dict(tomllib.loads(config_to_toml(cfg))) == cfg


def test_kept_fast_flowcnn_weights_track_a_shifted_photograph():
    """models/fast_flow.pt, the FastFlowCNN's trained weights kept in git so that a new checkout
    can export or go on training them (``--init``), loads as the recorded fast preset, and on a
    real photograph shifted by a known sub-image offset it recovers the offset (an untrained or
    damaged net does not: its flow is a few px of noise)."""
    import numpy as np
    from skimage import data as skdata

    from effiscene.nn.flow_fast import FastFlowCNN

    path = Path(__file__).resolve().parents[1] / "models" / "fast_flow.pt"
    cfg, nets = load_nets_and_config(path)
    flow = nets["flow"]
    assert isinstance(flow, FastFlowCNN) and cfg.model.flow_kind == "fast"
    assert cfg.model.flow_preset == "wide"
    img = skdata.astronaut().astype(np.float32) / 255.0  # 512x512 RGB, not a reserved photograph
    dx, dy, (y0, x0) = 6, -4, (200, 48)
    crop = lambda y, x: torch.from_numpy(img[y : y + 128, x : x + 416].transpose(2, 0, 1).copy())[None]
    a, b = crop(y0, x0), crop(y0 - dy, x0 - dx)  # b at p + (dx, dy) shows what a shows at p
    with torch.no_grad():
        f = flow(a, b)[0].numpy()
    inner = (slice(16, -16), slice(16, -16))
    assert abs(float(np.median(f[0][inner])) - dx) < 0.5
    assert abs(float(np.median(f[1][inner])) - dy) < 0.5


def _trained_looking(net, seed: int) -> None:
    """Random non-trivial weights and BatchNorm statistics (a freshly built net has 1/0 ones)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in net.state_dict().items():
            if t.is_floating_point():
                t.copy_(torch.rand(t.shape, generator=g) + 0.5 if "running_var" in name
                        else 0.3 * torch.randn(t.shape, generator=g))


def test_widened_fast_flowcnn_computes_what_the_narrow_one_did():
    """Every output of the wide net initialised from a small one equals the small one's: eval mode
    (running statistics) and train mode (batch statistics), final flow and the whole sequence;
    and its new channels do get gradients (the zeros are not a dead end)."""
    from effiscene.nn.factory import build_flow_net
    from effiscene.nn.flow_fast import widen_state_dict

    small, wide = build_flow_net("fast", "small", iters=2), build_flow_net("fast", "wide", iters=2)
    _trained_looking(small, 0)
    wide.load_state_dict(widen_state_dict(small.state_dict(), wide))
    torch.manual_seed(1)
    a, b = torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128)
    with torch.no_grad():
        small.eval(), wide.eval()
        ref = small(a, b)
        assert float(ref.abs().mean()) > 0.05  # the test means something: the flow is not ~0
        assert torch.allclose(wide(a, b), ref, atol=1e-4, rtol=1e-4)
        small.train(), wide.train()
        for x, y in zip(small.forward_train(a, b), wide.forward_train(a, b), strict=True):
            assert torch.allclose(x, y, atol=1e-4, rtol=1e-4)
    wide.zero_grad()
    wide.forward_train(a, b)[-1].abs().mean().backward()
    new_in = wide.encoder.proj8.weight.grad[:, small.encoder.proj8.weight.shape[1]:]
    assert float(new_in.abs().sum()) > 0  # the zeroed weights from the new channels will move
    # widths it cannot carry over exactly are refused by name
    with pytest.raises(ValueError, match="match_dim|proj16"):
        widen_state_dict(small.state_dict(), build_flow_net("fast", "wide", match_dim=128))
    with pytest.raises(ValueError, match="update"):
        widen_state_dict(small.state_dict(), build_flow_net("fast", "wide", refine_dim=96))
    with pytest.raises(ValueError, match="narrower net"):
        widen_state_dict(build_flow_net("fast", "wide").state_dict(), build_flow_net("fast", "small"))


def test_widen_checkpoint_and_cli(app, tmp_path):
    src = _ckpt(tmp_path / "small.ckpt", 0, 7, flow_kind="fast")
    out = widen_checkpoint(src, tmp_path / "wide.ckpt", "wide")
    ck = load_checkpoint(out)
    assert ck["config"]["model"]["flow_preset"] == "wide" and ck["widened_from"]["step"] == 7
    assert "optimizer" not in ck
    cfg, nets = load_nets_and_config(out)
    assert nets["flow"].config.preset == "wide" and cfg.model.flow_preset == "wide"
    r = CliRunner()
    res = r.invoke(app, ["ckpt", "widen", str(src), str(tmp_path / "w2.ckpt")])
    assert res.exit_code == 0, res.output
    raft = _ckpt(tmp_path / "raft.ckpt", 0, 1)
    for args, what in (
        (["ckpt", "widen", str(raft), str(tmp_path / "x.ckpt")], "fast FlowCNN"),
        (["ckpt", "widen", str(out), str(tmp_path / "x.ckpt")], "already"),
        (["ckpt", "widen", str(src), str(tmp_path / "x.ckpt"), "--preset", "huge"], "flow_preset"),
        (["ckpt", "widen", str(src), str(tmp_path / "x.ckpt"), "--preset", "full"], "does not widen"),
    ):
        res = r.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert what in res.output, (what, res.output)
    assert not (tmp_path / "x.ckpt").exists()
