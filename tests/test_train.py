"""Trainer: config, data/augmentation, trainable sets, a short run, resume, CLI.

Everything runs on generated scenes at 64×128 with the small presets and one
RAFT iteration, so the whole file stays within a few tens of seconds on 2 cores.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate
from typer.testing import CliRunner

from effiscene.data import FrameSample
from effiscene.errors import InputError, ModelError
from effiscene.geometry.camera import resize_intrinsics
from effiscene.train.checkpoint import load_checkpoint, load_nets
from effiscene.train.config import (
    DataConfig,
    TrainConfig,
    config_from_dict,
    config_to_toml,
    default_config,
    load_config,
)
from effiscene.train.dataset import EpochSampler, PairDataset, augment_params, open_dataset, prepare_sample, split_indices
from effiscene.train.stages import StageModel, trainable_names
from effiscene.train.trainer import read_log, train

REPO = Path(__file__).resolve().parent.parent
SIZE = [64, 128]  # H != W; divisible by RAFT's 8 and the small DepthCNN's 32
LOG_KEYS = {"step", "loss", "lr", "seconds"}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="session")
def scenes(tmp_path_factory) -> Path:
    """8 generated KITTI-layout pairs at 80×160 (bigger than SIZE, so crops move)."""
    from effiscene.synth import write_kitti2015

    root = tmp_path_factory.mktemp("scenes")
    write_kitti2015(root, 8, seed=3, size=(80, 160))
    return root


def tiny_config(stage: int, root: Path, **kw):
    cfg = default_config(stage)
    cfg.data.root = str(root)
    cfg.data.size = list(SIZE)
    cfg.data.batch = 2
    cfg.data.workers = 0
    cfg.model.flow_iters = 1
    cfg.log_every = 1
    cfg.val_every = 0
    cfg.ckpt_every = 0
    cfg.threads = 1
    for k, v in kw.items():
        obj = cfg
        *path, last = k.split("__")
        for p in path:
            obj = getattr(obj, p)
        setattr(obj, last, v)
    return cfg.validate()


# ----------------------------------------------------------------------- config


def test_default_config_is_paper_schedule():
    c1, c2, c3 = (default_config(s) for s in (1, 2, 3))
    assert (c1.optim.lr, c2.optim.lr, c3.optim.lr) == (1e-4, 1e-4, 1.25e-5)
    assert (c1.optim.beta1, c1.optim.beta2, c1.optim.weight_decay) == (0.9, 0.99, 1e-5)
    assert (c1.optim.lr_step, c1.optim.lr_decay) == (50_000, 0.5)
    assert (c1.data.batch, c1.data.size) == (4, [256, 832])
    assert (c1.loss.lambda_f, c1.loss.lambda_s, c1.loss.lambda_d, c1.loss.lambda_r) == (1.0, 0.5, 1.0, 0.0)
    assert (c2.loss.lambda_r, c2.loss.lambda_bnd, c2.loss.lambda_d) == (1.0, 0.023, 0.0)
    w3 = c3.loss.weights()
    assert (w3.lambda_r, w3.lambda_d, w3.lambda_bnd, w3.lambda_unc, w3.lambda_f) == (1.0, 1.0, 0.023, 1.0, 0.0)
    assert c1.loss.lambda_rho == 0.003


def test_config_toml_round_trip_and_shipped_files(tmp_path):
    cfg = default_config(3)
    cfg.data.size = [128, 416]
    cfg.model.flow_iters = 4
    cfg.init = "runs/s2/last.ckpt"
    again = config_from_dict(tomllib.loads(config_to_toml(cfg)))
    assert again == cfg
    for s in (1, 2, 3):
        assert load_config(REPO / "configs" / f"stage{s}.toml") == default_config(s)


def test_config_partial_file_unknown_key_and_stage_mismatch(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("stage = 2\n[optim]\nlr = 3e-4\n[data]\nsize = [128, 416]\n")
    cfg = load_config(p)
    assert cfg.stage == 2 and cfg.optim.lr == 3e-4 and cfg.data.size == [128, 416]
    assert cfg.loss.lambda_bnd == 0.023  # untouched keys keep the stage defaults
    with pytest.raises(InputError, match="stage"):
        load_config(p, stage=3)
    p.write_text("[optim]\nlearning_rate = 1.0\n")
    with pytest.raises(InputError, match="learning_rate"):
        load_config(p)
    p.write_text("[optim]\nlr = 'fast'\n")
    with pytest.raises(InputError, match="optim.lr"):
        load_config(p)


def test_model_config_declarations_give_build_args_merge_keys_and_checks():
    """One declaration per model key: the builder arguments, the keys merged with each
    network and the checks all follow from it; keys stay flat in TOML and checkpoints."""
    import dataclasses

    from effiscene.rfm.constants import ALPHA, EVIDENCE_DELTA
    from effiscene.train.config import NET_CONFIG_KEYS, ModelConfig

    m = ModelConfig()
    assert (m.rfm_alpha, m.rfm_evidence_delta, m.rfm_evidence_tau) == (ALPHA, EVIDENCE_DELTA, 0.0)
    names = [f.name for f in dataclasses.fields(ModelConfig)]
    assert sorted(k for keys in NET_CONFIG_KEYS.values() for k in keys) == sorted(names)  # each key in one net
    assert NET_CONFIG_KEYS["rfm"] == ("rfm_alpha", "rfm_evidence_tau", "rfm_evidence_delta")
    assert "depth_max_disp" in NET_CONFIG_KEYS["depth"] and "pnp_step" in NET_CONFIG_KEYS["pose"]
    m = ModelConfig(depth_kind="volume", depth_max_disp=24, flow_iters=3, rfm_evidence_tau=0.03)
    assert m.builder_args("depth") == ({"kind": "volume", "preset": "small"}, {"max_disp": 24})
    assert m.builder_args("flow") == ({"kind": "raft", "preset": "small"}, {"iters": 3})
    assert m.builder_args("rfm")[1] == {"alpha": ALPHA, "evidence_tau": 0.03, "evidence_delta": EVIDENCE_DELTA}
    # a PWC FlowCNN ignores flow_iters (every preset sets it), but RAFT-only heads are refused
    assert ModelConfig(flow_kind="pwc", flow_iters=2).builder_args("flow") == ({"kind": "pwc", "preset": "small"}, {})
    # the fast FlowCNN (issue 13) takes the refinement count and the x8 upsampling keys
    fast = ModelConfig(flow_kind="fast", flow_iters=2, flow_upsample="convex", flow_mask_dim=16)
    assert fast.builder_args("flow") == ({"kind": "fast", "preset": "small"}, {"iters": 2, "upsample": "convex", "mask_dim": 16})
    assert ModelConfig(depth_pyramid=[8, 16]).builder_args("depth")[1] == {"pyramid": (8, 16)}
    assert ModelConfig(flow_kind="fast", flow_pad="edge").builder_args("flow")[1] == {"pad": "edge"}
    for bad, match in (
        (dict(depth_max_disp=16), "depth_max_disp.*depth_kind = 'pwc'"),
        (dict(depth_kind="volume", depth_corr="cosine"), "depth_corr"),
        (dict(flow_kind="pwc", flow_mask_dim=8), "flow_mask_dim"),
        (dict(flow_kind="pwc", flow_upsample="convex"), "flow_kind = 'raft' or 'fast'"),
        (dict(flow_kind="gru"), "flow_kind: must be one of raft, pwc, fast"),
        (dict(flow_kind="fast", flow_pad="reflect"), "flow_pad: must be one of zeros, edge"),
        (dict(flow_pad="edge"), "flow_pad.*flow_kind = 'fast'"),
        (dict(pose="dnn"), "model.pose: must be one of pnp, posenet"),
        (dict(flow_iters=0), "flow_iters: must be a number >= 1"),
        (dict(rfm_evidence_tau=-0.1), "rfm_evidence_tau"),
        (dict(depth_pyramid=[8, 0]), "depth_pyramid"),
    ):
        with pytest.raises(InputError, match=match):
            ModelConfig(**bad).check()
    cfg = default_config(2)
    cfg.model.depth_kind, cfg.model.depth_max_disp = "volume", 8
    flat = tomllib.loads(config_to_toml(cfg))["model"]
    assert flat["depth_max_disp"] == 8 and "flow_iters" not in flat  # flat keys, None omitted
    assert config_from_dict({"model": flat}).model == cfg.model


def test_every_config_in_configs_loads_and_builds(tmp_path):
    """configs/ holds the stage defaults and the shipped recipe: each file loads and builds
    its networks, and configs/ship/train.sh names only files that exist."""
    from effiscene.train.stages import build_nets

    files = sorted((REPO / "configs").rglob("*.toml"))
    assert len(files) >= 3
    for path in files:
        cfg = load_config(path)
        nets = build_nets(cfg.model)
        assert {"flow", "depth", "rfm"} <= set(nets), path
    recipe = (REPO / "configs" / "ship" / "train.sh").read_text()
    named = set(__import__("re").findall(r"configs/ship/[\w.]+\.toml", recipe))
    assert named and all((REPO / n).is_file() for n in named), named
    assert "python configs/ship" not in recipe  # the checkpoint tools are `effiscene ckpt`
    assert {p.relative_to(REPO).as_posix() for p in (REPO / "configs" / "ship").glob("*.toml")} == named
    # the FastFlowCNN's recipe (rounds 6-9), the record of rounds 1-5 and the fine-tunes name every
    # configs/fast file, and only files that exist
    fast = [(REPO / "configs" / "fast" / s).read_text() for s in ("train.sh", "train_chain.sh", "finetune.sh")]
    named_fast = [set(__import__("re").findall(r"configs/fast/[\w.]+\.toml", r)) for r in fast]
    assert all(named_fast), named_fast
    assert set().union(*named_fast) == {p.relative_to(REPO).as_posix() for p in (REPO / "configs" / "fast").glob("*.toml")}
    # the DepthCNN fine-tune names every configs/depth file
    depth_recipe = (REPO / "configs" / "depth" / "train.sh").read_text()
    depth = set(__import__("re").findall(r"configs/depth/[\w.]+\.toml", depth_recipe))
    assert depth == {p.relative_to(REPO).as_posix() for p in (REPO / "configs" / "depth").glob("*.toml")}, depth


# ------------------------------------------------------------------ data / aug


def _sample(h=40, w=64) -> FrameSample:
    rng = np.random.default_rng(0)
    img = rng.random((h, w, 3), dtype=np.float32)
    K = np.array([[50.0, 0, 30.5], [0, 45.0, 18.25], [0, 0, 1]])
    return FrameSample("x", img, img.copy(), rng.random((h, w, 3), dtype=np.float32), K, 0.54)


def test_still_pairs_are_motionless_with_zero_targets():
    """data.still_pairs: that fraction of training samples becomes a pair where nothing moves
    (the first frame twice, or one textureless field for all three frames, each with its own
    noise), and their teacher flows and pose targets become zero; other samples are untouched."""

    class Flows:  # a teacher cache whose flows are never zero
        canvas, path = (44, 70), "cache"

        def crop(self, index, oy, ox, h, w):
            return np.full((2, h, w), 3.0, np.float32), np.full((2, h, w), -3.0, np.float32)

    class Poses:
        def get(self, index):
            return np.full(6, 0.5, np.float32), False

    rng = np.random.default_rng(1)
    imgs = [rng.random((40, 64, 3), dtype=np.float32) for _ in range(3)]
    base = [FrameSample("x", *imgs, np.array([[50.0, 0, 30.5], [0, 45.0, 18.25], [0, 0, 1]]), 0.54)]
    kinds = []
    cfg = DataConfig(size=[40, 64], crop_scale=1.1, still_pairs=0.99)
    ds = PairDataset(base, [0], cfg, train=True, seed=0, teacher=Flows(), poses=Poses())
    for epoch in range(16):
        item = ds[(0, epoch)]
        a, b, r = item["img1"], item["img2"], item["right"]
        assert float(item["teacher_fw"].abs().max()) == 0 and float(item["teacher_bw"].abs().max()) == 0
        assert float(item["teacher_pose"].abs().max()) == 0 and bool(item["teacher_pose_valid"])
        assert 0 < float((a - b).abs().mean()) < 0.03  # the same frame, its own noise
        assert float(item["still"]) == 1.0
        if float(a.std(dim=(1, 2)).max()) < 0.05:  # textureless: one field for all three frames
            assert float((a - r).abs().mean()) < 0.03
            kinds.append("blank")
        else:
            assert float((a - r).abs().mean()) > 0.2  # the stereo partner stays the real one
            kinds.append("copy")
    assert set(kinds) == {"blank", "copy"}
    plain = PairDataset(base, [0], DataConfig(size=[40, 64], crop_scale=1.1), train=True, seed=0, teacher=Flows())[(0, 0)]
    assert float(plain["teacher_fw"].min()) == 3.0 and float((plain["img1"] - plain["img2"]).abs().mean()) > 0.1
    assert float(plain["still"]) == 0.0
    for bad in (1.0, -0.1):
        with pytest.raises(InputError, match="still_pairs"):
            TrainConfig(data=DataConfig(still_pairs=bad)).validate()


def test_still_textureless_sets_the_share_of_textureless_still_pairs():
    """data.still_textureless: 1 makes every still pair a textureless field, 0 every one the
    first frame twice, 0.75 about three in four textureless; outside [0, 1] it is refused."""
    rng = np.random.default_rng(2)
    imgs = [rng.random((40, 64, 3), dtype=np.float32) for _ in range(3)]
    base = [FrameSample("x", *imgs, np.array([[50.0, 0, 30.5], [0, 45.0, 18.25], [0, 0, 1]]), 0.54)]

    def blank_share(share: float, n: int) -> float:
        cfg = DataConfig(size=[40, 64], crop_scale=1.1, still_pairs=0.99, still_textureless=share)
        ds = PairDataset(base, [0], cfg, train=True, seed=3)
        blank = [float(ds[(0, e)]["img1"].std(dim=(1, 2)).max()) < 0.05 for e in range(n)]
        return float(np.mean(blank))

    assert blank_share(1.0, 12) == 1.0
    assert blank_share(0.0, 12) == 0.0
    assert 0.6 < blank_share(0.75, 80) < 0.9
    for bad in (1.5, -0.1):
        with pytest.raises(InputError, match="still_textureless"):
            TrainConfig(data=DataConfig(still_textureless=bad)).validate()


def test_still_loss_term_is_validated_and_reaches_only_the_flow_net(scenes):
    """loss.lambda_z: refused below 0, outside stage 1 and without still pairs; in a stage-1 run
    L_z is the squared flow of the batch's still samples and its gradient reaches the flow net only."""
    from effiscene.train.config import LossConfig

    with pytest.raises(InputError, match="lambda_z"):
        TrainConfig(loss=LossConfig(lambda_z=-1.0), data=DataConfig(still_pairs=0.1)).validate()
    with pytest.raises(InputError, match="still_pairs"):
        TrainConfig(loss=LossConfig(lambda_z=1.0)).validate()
    with pytest.raises(InputError, match="stage-1"):
        tiny_config(2, scenes, loss__lambda_z=1.0, data__still_pairs=0.5)
    torch.manual_seed(0)
    cfg = tiny_config(1, scenes, model__flow_kind="fast", loss__lambda_d=0.0, loss__lambda_f=0.0, loss__lambda_s=0.0,
                      loss__lambda_z=1.0, data__still_pairs=0.5)
    model = StageModel(cfg)
    batch = _batch(scenes, cfg)
    for flags in ([0.0, 0.0], [1.0, 0.0], [0.0, 1.0]):
        batch["still"] = torch.tensor(flags)
        out = model(batch)
        assert set(out) == {"L_z", "loss"}
        if not any(flags):
            assert float(out["L_z"].detach()) == 0.0
            continue
        k = flags.index(1.0)
        with torch.no_grad():
            fw, bw = model._flows_train(batch["img1"], batch["img2"])
            fw_l, bw_l, gamma = model.sequence_loss_inputs(fw, bw)
        from effiscene.losses.flow import sequence_weights

        want = sum(w * 0.5 * float(f[k].square().sum(0).mean() + g[k].square().sum(0).mean())
                   for w, f, g in zip(sequence_weights(len(fw_l), gamma), fw_l, bw_l))
        assert float(out["L_z"].detach()) == pytest.approx(want, rel=1e-4) and want > 0
    model.zero_grad()
    out["loss"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.flow.parameters())
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for p in model.depth.parameters())
    # validation builds its batches by sample_tensors too: they carry the flag (0), so L_z is 0 there
    from effiscene.train.validate import validate

    res = validate(model, open_dataset(scenes), [0], cfg.data.size)
    assert res["loss"]["L_z"] == 0.0 and res["n"] == 1


def test_teacher_occluded_weight_is_validated():
    from effiscene.train.config import LossConfig

    for bad in (1.5, -0.1):
        with pytest.raises(InputError, match="teacher_occluded"):
            TrainConfig(loss=LossConfig(teacher_occluded=bad)).validate()
    TrainConfig(loss=LossConfig(teacher_occluded=1.0)).validate()


def test_crop_shifts_principal_point_and_photometric_is_shared():
    s = _sample()
    cfg = DataConfig(size=[32, 48], crop_scale=1.25)
    aug = augment_params(np.random.default_rng(5), cfg, s.hw, (32, 48))
    (l0, l1, r0), K = prepare_sample(s, (32, 48), aug)
    assert l0.shape == (32, 48, 3)
    big = aug["resize"]
    assert big == (40, 60)
    oy, ox = aug["crop"]
    Kb = resize_intrinsics(s.K, s.hw, big)
    expect = Kb.copy()
    expect[0, 2] -= ox
    expect[1, 2] -= oy
    np.testing.assert_allclose(K, expect)
    assert K[0, 0] == pytest.approx(50.0 * 60 / 64) and K[1, 1] == pytest.approx(45.0 * 40 / 40)
    # the same photometric change on every image: identical inputs stay identical
    np.testing.assert_array_equal(l0, l1)
    assert not np.allclose(l0, r0)
    # no augmentation: only a resize
    (m0, _, _), K2 = prepare_sample(s, (32, 48), None)
    np.testing.assert_allclose(K2, resize_intrinsics(s.K, s.hw, (32, 48)))


def test_crop_content_matches_shifted_window():
    s = _sample()
    cfg = DataConfig(size=[32, 48], crop_scale=1.25, photometric=False)
    aug = augment_params(np.random.default_rng(11), cfg, s.hw, (32, 48))
    (l0, _, _), _ = prepare_sample(s, (32, 48), aug)
    from effiscene.data.transforms import resize_image

    oy, ox = aug["crop"]
    np.testing.assert_array_equal(l0, resize_image(s.left_t, aug["resize"])[oy : oy + 32, ox : ox + 48])


def test_dataset_deterministic_per_epoch_and_index(scenes):
    cfg = tiny_config(1, scenes)
    base = open_dataset(scenes)
    ds = PairDataset(base, range(len(base)), cfg.data, seed=0)
    a, b, c = ds[(3, 0)], ds[(3, 0)], ds[(3, 1)]
    assert a["img1"].shape == (3, 64, 128) and a["K"].shape == (3, 3)
    assert torch.equal(a["img1"], b["img1"]) and torch.equal(a["K"], b["K"])
    assert not torch.equal(a["img1"], c["img1"])  # another epoch, another augmentation
    assert float(a["baseline"]) == pytest.approx(0.54)


def test_epoch_sampler_resume_and_ranks():
    ds = list(range(10))
    full = list(EpochSampler(ds, seed=1).__iter__())
    s = EpochSampler(ds, seed=1)
    s.set_position(0, 4)
    assert list(s) == full[4:]
    s.set_position(1, 0)
    assert [i for i, e in s] != [i for i, _ in full] and all(e == 1 for _, e in s)
    r0 = {i for i, _ in EpochSampler(ds, num_replicas=2, rank=0, seed=1)}
    r1 = {i for i, _ in EpochSampler(ds, num_replicas=2, rank=1, seed=1)}
    assert not r0 & r1 and len(r0) == len(r1) == 5


def test_open_dataset_rejects_unknown_layout(tmp_path):
    with pytest.raises(InputError, match="KITTI raw"):
        open_dataset(tmp_path)


# ------------------------------------------------------------- trainable sets


def _batch(root: Path, cfg) -> dict:
    base = open_dataset(root)
    ds = PairDataset(base, range(len(base)), cfg.data, seed=0)
    b = default_collate([ds[(0, 0)], ds[(1, 0)]])
    b.pop("index")
    return b


@pytest.mark.parametrize(
    "stage,pose,kind",
    [(1, "pnp", "raft"), (2, "pnp", "raft"), (3, "pnp", "raft"), (1, "posenet", "raft"), (3, "pnp", "pwc"),
     (1, "pnp", "fast"), (3, "pnp", "fast")],
)
def test_gradients_reach_exactly_the_trainable_set(scenes, stage, pose, kind):
    torch.manual_seed(0)
    cfg = tiny_config(stage, scenes, model__pose=pose, model__flow_kind=kind)
    if pose == "posenet":
        cfg.loss.lambda_r = 1.0
    model = StageModel(cfg)
    out = model(_batch(scenes, cfg))
    assert torch.isfinite(out["loss"]) and float(out["loss"].detach()) > 0
    out["loss"].backward()
    trainable = set(trainable_names(stage, pose))
    assert trainable == {1: {"flow", "depth"}, 2: {"rfm"}, 3: {"flow", "depth", "rfm"}}[stage] | ({"pose"} if pose == "posenet" else set())
    for name, net in model.nets().items():
        for pname, p in net.named_parameters():
            if name in trainable:
                assert p.requires_grad and p.grad is not None, f"{name}.{pname} got no gradient"
                assert torch.isfinite(p.grad).all(), f"{name}.{pname}"
            else:
                assert not p.requires_grad and p.grad is None, f"{name}.{pname} should be frozen"
        if name in trainable:
            total = sum(float(p.grad.abs().sum()) for p in net.parameters())
            assert total > 0, name
            assert net.training
        else:
            assert not net.training  # frozen networks stay in eval mode


# ---------------------------------------------------------------- short runs


def test_stage1_run_lowers_photometric_loss(scenes, tmp_path):
    # one fixed batch (2 pairs, no augmentation) so the 20 steps see the same data
    cfg = tiny_config(1, scenes, steps=20, data__val_count=6, data__crop_scale=1.0, data__photometric=False)
    cfg.optim.lr = 2e-3
    res = train(cfg, tmp_path / "run")
    rows = read_log(tmp_path / "run" / "log.jsonl")
    assert [r["step"] for r in rows] == list(range(1, 21)) and res.step == 20
    assert LOG_KEYS | {"L_f", "L_s", "L_d", "L_d_photo"} <= set(rows[0])
    first = np.mean([r["L_f"] for r in rows[:3]])
    last = np.mean([r["L_f"] for r in rows[-3:]])
    assert last < 0.98 * first, (first, last)
    assert np.mean([r["L_d_photo"] for r in rows[-3:]]) < np.mean([r["L_d_photo"] for r in rows[:3]])
    assert rows[-1]["lr"] == pytest.approx(2e-3)
    assert (tmp_path / "run" / "config.toml").is_file()
    saved = load_config(tmp_path / "run" / "config.toml")
    assert saved == cfg
    ckpt = load_checkpoint(tmp_path / "run" / "last.ckpt")
    assert ckpt["step"] == 20 and ckpt["stage"] == 1 and {"flow", "depth", "rfm"} <= set(ckpt["nets"])
    nets = load_nets(ckpt)
    for k, v in nets["flow"].state_dict().items():
        assert torch.equal(v, ckpt["nets"]["flow"]["state_dict"][k])


def test_resume_continues_the_same_loss_curve(scenes, tmp_path):
    # augmentation on, 8 pairs / batch 2 = 4 steps per epoch: the resume is mid-epoch
    cfg6 = tiny_config(1, scenes, steps=6)
    train(cfg6, tmp_path / "a")
    cfg3 = tiny_config(1, scenes, steps=3)
    train(cfg3, tmp_path / "b")
    train(tiny_config(1, scenes, steps=6), tmp_path / "b", resume=True)
    a = read_log(tmp_path / "a" / "log.jsonl")
    b = read_log(tmp_path / "b" / "log.jsonl")
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5, 6]
    for ra, rb in zip(a, b):
        for k in ("loss", "L_f", "L_d"):
            assert rb[k] == pytest.approx(ra[k], rel=1e-4, abs=1e-6), (ra["step"], k)
    assert b[-1]["seconds"] >= b[2]["seconds"]  # time accumulates over the resume
    with pytest.raises(InputError, match="checkpoint"):
        train(cfg6, tmp_path / "empty", resume=True)


def test_resume_of_a_checkpoint_written_before_newer_model_keys(scenes, tmp_path):
    """A checkpoint whose saved model config lacks keys added since (round 2's has no
    model.depth_kind) resumes; a real model change is still refused."""
    train(tiny_config(1, scenes, steps=1), tmp_path / "old")
    path = tmp_path / "old" / "last.ckpt"
    ckpt = torch.load(path, weights_only=False)
    for key in ("depth_kind", "depth_max_disp"):
        ckpt["config"]["model"].pop(key)
    torch.save(ckpt, path)
    train(tiny_config(1, scenes, steps=2), tmp_path / "old", resume=True)
    assert [r["step"] for r in read_log(tmp_path / "old" / "log.jsonl")] == [1, 2]
    with pytest.raises(ModelError, match="another stage or model config"):
        train(tiny_config(1, scenes, steps=3, model__depth_kind="volume"), tmp_path / "old", resume=True)


def test_stage2_from_stage1_trains_rfm_only(scenes, tmp_path):
    s1 = tiny_config(1, scenes, steps=1)
    train(s1, tmp_path / "s1")
    init = load_checkpoint(tmp_path / "s1" / "last.ckpt")
    s2 = tiny_config(2, scenes, steps=2, init=str(tmp_path / "s1" / "last.ckpt"))
    s2.optim.lr = 1e-2
    train(s2, tmp_path / "s2")
    after = load_checkpoint(tmp_path / "s2" / "last.ckpt")
    for net in ("flow", "depth"):
        for k, v in init["nets"][net]["state_dict"].items():
            assert torch.equal(v, after["nets"][net]["state_dict"][k]), f"{net}.{k} changed in stage 2"
    changed = [k for k, v in init["nets"]["rfm"]["state_dict"].items() if not torch.equal(v, after["nets"]["rfm"]["state_dict"][k])]
    assert changed
    rows = read_log(tmp_path / "s2" / "log.jsonl")
    assert {"L_r", "L_bnd", "pnp_valid", "m_r_mean"} <= set(rows[-1])


# ------------------------------------------------------------------------ CLI


def test_cli_help_and_two_step_run(scenes, tmp_path):
    from effiscene.cli.main import app

    runner = CliRunner()
    r = runner.invoke(app, ["train", "--help"])
    assert r.exit_code == 0
    for flag in ("--stage", "--data", "--steps", "--size", "--batch", "--resume", "--config", "--init", "--flow-kind", "--json"):
        assert flag in r.output
    out = tmp_path / "cli"
    args = ["train", "--stage", "1", "--data", str(scenes), "--steps", "2", "--size", "64x128", "--batch", "2",
            "--out", str(out), "--flow-iters", "1", "--workers", "0", "--log-every", "1", "--val-count", "1",
            "--val-every", "2", "--json", str(tmp_path / "s.json")]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    rows = read_log(out / "log.jsonl")
    assert len(rows) == 2 and LOG_KEYS | {"L_f", "L_s", "L_d"} <= set(rows[0])
    val = read_log(out / "val.jsonl")
    assert val[0]["step"] == 2 and val[0]["n"] == 1
    assert {"epe_all", "fl_all"} <= set(val[0]["flow"]) and "abs_rel" in val[0]["depth"] and "mean_iou" in val[0]["seg"]
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["step"] == 2 and summary["stage"] == 1
    # stage 2 from that checkpoint: the networks' config (1 RAFT iteration) comes with --init
    r = runner.invoke(app, ["train", "--stage", "2", "--data", str(scenes), "--steps", "1", "--size", "64x128", "--batch", "2",
                            "--out", str(tmp_path / "cli2"), "--workers", "0", "--init", str(out / "last.ckpt")])
    assert r.exit_code == 0, r.output
    assert load_config(tmp_path / "cli2" / "config.toml").model.flow_iters == 1
    assert {"L_r", "L_bnd"} <= set(read_log(tmp_path / "cli2" / "log.jsonl")[-1])
    # bad input: one line, exit code 2
    r = runner.invoke(app, ["train", "--stage", "1", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "no such folder" in r.output
    r = runner.invoke(app, ["train", "--out", str(out), "--resume", "--steps", "3", "--batch", "3"])
    assert r.exit_code == 2 and "cannot change" in r.output


def test_cli_stage1_smoke_run_of_the_fast_flowcnn(scenes, tmp_path):
    """`effiscene train --flow-kind fast --preset wide`: a few stage-1 steps, a finite loss, a
    checkpoint that rebuilds the wide FastFlowCNN with its refinement count."""
    from effiscene.cli.main import app
    from effiscene.nn import FastFlowCNN

    out = tmp_path / "fast"
    r = CliRunner().invoke(app, ["train", "--stage", "1", "--data", str(scenes), "--steps", "3", "--size", "64x128",
                                 "--batch", "2", "--out", str(out), "--flow-kind", "fast", "--flow-iters", "2",
                                 "--preset", "wide", "--workers", "0", "--log-every", "1"])
    assert r.exit_code == 0, r.output
    rows = read_log(out / "log.jsonl")
    assert [row["step"] for row in rows] == [1, 2, 3] and all(np.isfinite(row["L_f"]) for row in rows)
    saved = load_config(out / "config.toml").model
    # --preset wide is the fast FlowCNN's alone: the DepthCNN keeps its default preset
    assert (saved.flow_kind, saved.flow_preset, saved.depth_preset) == ("fast", "wide", "small")
    flow = load_nets(out / "last.ckpt")["flow"]
    assert isinstance(flow, FastFlowCNN) and flow.iters == 2


def test_seq_stride_keeps_the_last_iteration_and_its_weights(scenes):
    """seq_stride=k: iterations n−1, n−1−k, … with the same γ^(n−1−i) weights (renormalised)."""
    from effiscene.losses.flow import sequence_weights

    cfg = tiny_config(1, scenes, loss__seq_stride=3)
    model = StageModel(cfg)
    fw = [torch.full((1, 2, 4, 4), float(i)) for i in range(8)]
    bw = [-f for f in fw]
    sel_fw, sel_bw, gamma = model.sequence_loss_inputs(fw, bw)
    assert [int(f[0, 0, 0, 0]) for f in sel_fw] == [1, 4, 7]
    assert [int(-f[0, 0, 0, 0]) for f in sel_bw] == [1, 4, 7]
    g = cfg.loss.gamma
    full = sequence_weights(8, g)
    kept = [full[i] for i in (1, 4, 7)]
    np.testing.assert_allclose(sequence_weights(3, gamma), np.array(kept) / sum(kept), rtol=1e-12)
    cfg.loss.seq_stride = 0
    with pytest.raises(ValueError, match="seq_stride"):
        StageModel(cfg).sequence_loss_inputs(fw, bw)


def test_stage2_with_motion_evidence_trains_the_boundary(scenes):
    torch.manual_seed(0)
    cfg = tiny_config(2, scenes, model__rfm_evidence_tau=0.05)
    model = StageModel(cfg)
    assert model.rfm.evidence_tau == 0.05
    batch = _batch(scenes, cfg)
    out = model(batch)
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    grads = [p.grad for p in model.rfm.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    zero = torch.zeros_like(batch["img1"][:, :2])
    m_r, _g, _c = model.rigidity(batch, zero, zero, torch.ones_like(batch["img1"][:, :1]))
    assert m_r.shape == batch["img1"][:, :1].shape
    assert bool((m_r == 1).all())  # F^r = F^o: the rigid flow explains as well, never evidence: static
    model.rfm.evidence_tau = 0.0  # the paper's layer: the same inputs are not all static
    m_plain, _g, _c = model.rigidity(batch, zero, zero, torch.ones_like(batch["img1"][:, :1]))
    assert not bool((m_plain == 1).all())


def test_depth_only_stage1_and_partial_init_into_a_finer_depthcnn(scenes, tmp_path):
    """λf = λs = 0 trains DepthCNN alone (no flow forward); init_partial grows out_level 2 → 1."""
    torch.manual_seed(0)
    base = tiny_config(1, scenes)
    src = StageModel(base)
    from effiscene.train.checkpoint import init_from_checkpoint, net_record

    ckpt = {"nets": {n: net_record(n, net, base.model) for n, net in src.nets().items()}}
    cfg = tiny_config(1, scenes, model__depth_out_level=1, loss__lambda_f=0.0, loss__lambda_s=0.0)
    model = StageModel(cfg)
    with pytest.raises(Exception, match="depth"):
        init_from_checkpoint(model.nets(), ckpt, source="x")  # strict: the finer level is missing
    assert init_from_checkpoint(model.nets(), ckpt, source="x", partial=True) == ["flow", "depth", "rfm"]
    shared = [k for k, v in src.depth.state_dict().items() if k in model.depth.state_dict()]
    assert len(shared) < len(model.depth.state_dict())  # the new level's estimator is fresh
    for k in shared:
        assert torch.equal(model.depth.state_dict()[k], src.depth.state_dict()[k])
    out = model(_batch(scenes, cfg))
    assert "L_f" not in out and torch.isfinite(out["L_d"])
    out["loss"].backward()
    assert all(p.grad is None for p in model.flow.parameters())  # the flow net never ran
    assert all(p.grad is not None for p in model.depth.parameters())
    d = model.depth(_batch(scenes, cfg)["img1"], _batch(scenes, cfg)["right"])
    assert d.shape[-2:] == tuple(cfg.data.size)


def test_flow_only_stage1_skips_the_depth_net(scenes):
    """λd = 0 in stage 1 trains FlowCNN alone: no L_d, and DepthCNN gets no gradient (never ran)."""
    torch.manual_seed(0)
    cfg = tiny_config(1, scenes, model__depth_kind="volume", loss__lambda_d=0.0)
    model = StageModel(cfg)
    out = model(_batch(scenes, cfg))
    assert "L_d" not in out and torch.isfinite(out["L_f"]) and torch.isfinite(out["L_s"])
    out["loss"].backward()
    assert all(p.grad is None for p in model.depth.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.flow.parameters())


def test_depth_pyramid_override_builds_a_shallower_depthcnn_and_inits_partially(scenes):
    from effiscene.train.checkpoint import init_from_checkpoint, net_record

    torch.manual_seed(0)
    base = tiny_config(1, scenes)
    src = StageModel(base)
    ckpt = {"nets": {"depth": net_record("depth", src.depth, base.model)}}
    cfg = tiny_config(1, scenes, model__depth_pyramid=[16, 32, 48], model__depth_coarse_disp=6)
    model = StageModel(cfg)
    assert model.depth.config.pyramid == (16, 32, 48) and model.depth.config.coarse_disp == 6
    assert model.depth.size_divisor == 8
    assert init_from_checkpoint(model.nets(), ckpt, partial=True) == ["depth"]
    k = next(k for k in model.depth.state_dict() if k.startswith("pyramid") or "features" in k or "fpn" in k)
    assert torch.equal(model.depth.state_dict()[k], src.depth.state_dict()[k])


@pytest.mark.parametrize("key,value,default,bad", [("update", "linear", "softplus", "cubic"), ("corr", "cosine", "mean", "dot")])
def test_depthcnn_variants_are_configurable(scenes, key, value, default, bad):
    """model.depth_update / depth_corr build the variant; the defaults are the shipped network's."""
    torch.manual_seed(0)
    cfg = tiny_config(1, scenes, **{f"model__depth_{key}": value})
    model = StageModel(cfg)
    assert getattr(model.depth.config, key) == value
    assert getattr(StageModel(tiny_config(1, scenes)).depth.config, key) == default
    b = _batch(scenes, cfg)
    with torch.no_grad():
        d = model.depth(b["img1"], b["right"])
        d_same = model.depth(b["img1"], b["img1"])
    assert d.shape == b["img1"][:, :1].shape and float(d.min()) > 0  # positive disparities
    assert float((d - d_same).abs().mean()) > 0  # the right image reaches the output
    setattr(cfg.model, f"depth_{key}", bad)
    with pytest.raises(ValueError, match=f"depth_{key}"):
        StageModel(cfg)


def test_train_only_grows_a_convex_head_on_a_bilinear_flowcnn_and_trains_it_alone(scenes):
    """init_partial adds the convex mask head; train_only trains it alone, frozen BatchNorms in eval mode."""
    from effiscene.train.checkpoint import init_from_checkpoint, net_record

    torch.manual_seed(0)
    base = tiny_config(1, scenes, model__depth_kind="volume", loss__lambda_d=0.0)
    src = StageModel(base)
    ckpt = {"nets": {n: net_record(n, net, base.model) for n, net in src.nets().items()}}
    cfg = tiny_config(
        1, scenes, model__depth_kind="volume", loss__lambda_d=0.0, model__flow_upsample="convex",
        model__flow_mask_dim=16, train_only=["flow.update.mask_head"],
    )
    model = StageModel(cfg)
    with pytest.raises(ModelError, match="flow"):
        init_from_checkpoint(model.nets(), ckpt, source="x")  # strict: the mask head is missing
    init_from_checkpoint(model.nets(), ckpt, source="x", partial=True)
    batch = _batch(scenes, cfg)
    with torch.no_grad():  # the grown net starts where the bilinear one was, up to the half-pixel grid
        a = src.flow.eval()(batch["img1"], batch["img2"])
        b = model.flow.eval()(batch["img1"], batch["img2"])
        assert (a - b).abs().mean() < 0.1 * a.abs().mean() + 1e-3
    model.train()
    bn = [m for m in model.flow.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bn and not any(m.training for m in bn) and model.flow.update.mask_head.training
    out = model(batch)
    out["loss"].backward()
    for pname, p in model.flow.named_parameters():
        if pname.startswith("update.mask_head."):
            assert p.requires_grad and p.grad is not None, pname
        else:
            assert not p.requires_grad and p.grad is None, pname
    assert float(model.flow.update.mask_head[-1].weight.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="names no parameter"):
        StageModel(tiny_config(1, scenes, train_only=["flow.no_such_module"]))
    for key, value in (("model__flow_upsample", "nearest"), ("train_only", [])):
        with pytest.raises(InputError):
            tiny_config(1, scenes, **{key: value})
    with pytest.raises(InputError, match="flow_upsample"):
        tiny_config(1, scenes, model__flow_kind="pwc", model__flow_upsample="convex")


def test_lr_warmup_ramps_then_steps_and_resumes():
    from effiscene.train.trainer import make_scheduler

    cfg = default_config(1)
    cfg.optim.lr, cfg.optim.warmup, cfg.optim.lr_step, cfg.optim.lr_decay = 1e-3, 4, 6, 0.5
    p = torch.nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([p], lr=cfg.optim.lr)
    sched = make_scheduler(opt, cfg)
    lrs = []
    for _ in range(8):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    np.testing.assert_allclose(lrs, [2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3, 5e-4, 5e-4], rtol=1e-9)
    # resumed as the trainer does (optimizer state, then scheduler state), the schedule
    # goes on where the saved one was, not from the start of the warm-up
    opt2 = torch.optim.AdamW([p], lr=cfg.optim.lr)
    sched2 = make_scheduler(opt2, cfg)
    opt2.load_state_dict(opt.state_dict())
    sched2.load_state_dict(sched.state_dict())
    more = []
    for _ in range(6):
        more.append(opt2.param_groups[0]["lr"])
        opt2.step()
        sched2.step()
    np.testing.assert_allclose(more, [5e-4, 5e-4, 5e-4, 5e-4, 2.5e-4, 2.5e-4], rtol=1e-9)
    # without warm-up it is the plain StepLR older checkpoints saved
    cfg.optim.warmup = 0
    assert isinstance(make_scheduler(opt, cfg), torch.optim.lr_scheduler.StepLR)
    cfg.optim.warmup = -1
    with pytest.raises(Exception, match="optim.warmup"):
        cfg.validate()


def test_train_size_not_a_multiple_is_refused_before_any_work(tmp_path):
    """`effiscene train --size 60x200`: one line naming the multiple, exit 2, no run folder."""
    from typer.testing import CliRunner

    from effiscene.cli.main import app

    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", "--stage", "1", "--data", str(tmp_path / "nodata"), "--size", "60x200",
                                   "--steps", "1", "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "multiples of 32" in res.output and "64x224" in res.output, res.output
    assert not out.exists()


def test_distillation_needs_a_teacher_and_teaches_the_flow_net_only(scenes, tmp_path):
    """loss.lambda_t > 0: the teacher's FlowCNN (from a checkpoint) is frozen, outside the
    checkpointed state, and L_t alone reaches the student."""
    from effiscene.train.checkpoint import save_checkpoint
    from effiscene.train.stages import build_nets

    with pytest.raises(InputError, match="loss.teacher"):
        tiny_config(1, scenes, loss__lambda_t=1.0)
    with pytest.raises(InputError, match="no such checkpoint"):
        tiny_config(1, scenes, loss__lambda_t=1.0, loss__teacher=str(tmp_path / "missing.ckpt"))
    with pytest.raises(InputError, match="stage-1 term"):
        tiny_config(2, scenes, loss__lambda_t=1.0, loss__teacher=str(REPO / "models" / "weights.pt"))
    teacher_cfg = tiny_config(1, scenes)
    torch.manual_seed(1)
    teacher_nets = build_nets(teacher_cfg.model)
    ckpt = save_checkpoint(tmp_path / "teacher.ckpt", nets=teacher_nets, config=teacher_cfg, step=1)
    cfg = tiny_config(1, scenes, model__flow_kind="fast", loss__lambda_d=0.0, loss__lambda_f=0.0, loss__lambda_s=0.0,
                      loss__lambda_t=1.0, loss__teacher=str(ckpt))
    model = StageModel(cfg)
    assert not any(k.startswith("_teacher") for k in model.state_dict())
    batch = _batch(scenes, cfg)
    out = model(batch)
    assert set(out) >= {"L_t", "loss"} and float(out["loss"].detach()) == pytest.approx(float(out["L_t"].detach()))
    t_fw, _ = model.teacher_flows(batch["img1"], batch["img2"])
    with torch.no_grad():
        ref = teacher_nets["flow"].eval()(batch["img1"], batch["img2"])
    torch.testing.assert_close(t_fw, ref)  # the checkpoint's FlowCNN, in eval mode
    out["loss"].backward()
    assert all(p.grad is None for p in model._teacher.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.flow.parameters())


def test_teacher_cache_gives_the_teachers_flows_under_each_crop(scenes, tmp_path):
    """data.teacher_cache: the teacher runs once per pair on the crop canvas; a training sample's
    teacher flows are the crop of those, and a stage-1 run trains on them (L_t) with no live teacher."""
    from effiscene.nn.common import pad_to, unpad
    from effiscene.train.checkpoint import save_checkpoint
    from effiscene.train.stages import build_nets
    from effiscene.train.teacher import TeacherCache, crop_canvas, ensure_teacher_cache

    teacher_cfg = tiny_config(1, scenes)
    torch.manual_seed(2)
    tnets = build_nets(teacher_cfg.model)
    with torch.no_grad():  # a teacher with non-zero, varying flows
        for p in tnets["flow"].parameters():
            p.add_(0.05 * torch.randn_like(p))
    ckpt = save_checkpoint(tmp_path / "teacher.ckpt", nets=tnets, config=teacher_cfg, step=1)
    cache_dir = tmp_path / "cache"
    cfg = tiny_config(1, scenes, model__flow_kind="fast", loss__lambda_d=0.0, loss__lambda_f=0.0, loss__lambda_s=0.0,
                      loss__lambda_t=1.0, loss__teacher=str(ckpt), data__teacher_cache=str(cache_dir), steps=2)
    base = open_dataset(scenes)
    canvas = crop_canvas(cfg.data.size, cfg.data.crop_scale)
    assert canvas == (70, 141)  # 1.1 × 64x128
    cache = ensure_teacher_cache(cache_dir, ckpt, base, [0, 2, 5], canvas, str(scenes), batch=2)
    assert cache.flows.shape == (3, 4, *canvas) and not (tmp_path / "cache.partial").exists()
    ds = PairDataset(base, [0, 2, 5], cfg.data, train=True, seed=0, teacher=cache)
    item = ds[(1, 3)]  # pair 2 in epoch 3
    aug = augment_params(np.random.default_rng([0, 3, 1]), cfg.data, base[2].hw, tuple(cfg.data.size))
    from effiscene.data.transforms import resize_image

    t = lambda im: torch.from_numpy(np.ascontiguousarray(resize_image(im, canvas).transpose(2, 0, 1)))[None]
    a, b = t(base[2].left_t), t(base[2].left_t1)
    with torch.no_grad():
        x, pad = pad_to(torch.cat([a, b]), 8)
        y, _ = pad_to(torch.cat([b, a]), 8)
        full = unpad(tnets["flow"].eval()(x, y), pad)
    (oy, ox), (H, W) = aug["crop"], cfg.data.size
    want_fw, want_bw = full[0, :, oy : oy + H, ox : ox + W], full[1, :, oy : oy + H, ox : ox + W]
    assert float(want_fw.abs().mean()) > 0.05
    torch.testing.assert_close(item["teacher_fw"], want_fw, atol=2e-2, rtol=2e-3)  # stored as float16
    torch.testing.assert_close(item["teacher_bw"], want_bw, atol=2e-2, rtol=2e-3)
    # another teacher, or another split, is refused
    with pytest.raises(InputError, match="indices"):
        ensure_teacher_cache(cache_dir, ckpt, base, [0, 1], canvas, str(scenes))
    assert isinstance(TeacherCache(cache_dir), TeacherCache)
    # the cache belongs to the teacher's FlowCNN, not its file: a PoseNet added beside it keeps the
    # cache, a changed FlowCNN does not
    pose_cfg = tiny_config(1, scenes, model__pose="posenet")
    save_checkpoint(ckpt, nets={**tnets, "pose": build_nets(pose_cfg.model)["pose"]}, config=pose_cfg, step=1)
    assert ensure_teacher_cache(cache_dir, ckpt, base, [0, 2, 5], canvas, str(scenes)).flows.shape == cache.flows.shape
    with torch.no_grad():
        next(tnets["flow"].parameters()).add_(1e-3)
    save_checkpoint(ckpt, nets=tnets, config=teacher_cfg, step=1)
    with pytest.raises(InputError, match="teacher_flow_sha256"):
        ensure_teacher_cache(cache_dir, ckpt, base, [0, 2, 5], canvas, str(scenes))
    # a run builds its own cache (the training split), has no live teacher, and learns from L_t
    cfg.data.teacher_cache = str(tmp_path / "run_cache")
    train(cfg, tmp_path / "run")
    rows = read_log(tmp_path / "run" / "log.jsonl")
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["L_t"]) and r["loss"] == r["L_t"] for r in rows)
    assert TeacherCache(tmp_path / "run_cache").meta["indices"] == list(range(len(base)))
    assert StageModel(cfg)._teacher is None


def test_posenet_learns_the_pipelines_pnp_poses(scenes, models_dir, tmp_path):
    """L_p: pose targets are the runtime's PnP poses of each training pair (computed once);
    a stage-1 run with λp alone trains PoseNet and nothing else."""
    from effiscene.geometry.pose import from_rt
    from effiscene.nn import pose_vec_to_mat
    from effiscene.runtime.pipeline import Pipeline
    from effiscene.train.teacher import PoseTargets, ensure_pose_targets, pose6_from_matrix

    rot = np.array([[0.9950042, 0.0, 0.0998334], [0.0, 1.0, 0.0], [-0.0998334, 0.0, 0.9950042]])  # 0.1 rad about y
    T = from_rt(rot, np.array([0.2, -0.1, 1.5]))
    p6 = pose6_from_matrix(T)
    np.testing.assert_allclose(p6, [0.0, 0.1, 0.0, 0.2, -0.1, 1.5], atol=1e-6)
    np.testing.assert_allclose(pose_vec_to_mat(torch.from_numpy(p6)[None])[0].numpy(), T, atol=1e-6)

    base = open_dataset(scenes)
    targets = ensure_pose_targets(tmp_path / "poses", models_dir, base, [1, 4], str(scenes), threads=1)
    want = Pipeline.from_dir(models_dir, threads=1)(base[4].left_t, base[4].left_t1, base[4].right_t, base[4].K,
                                                     base[4].baseline)
    got, ok = targets.get(4)
    np.testing.assert_allclose(got, pose6_from_matrix(want.T_t1_t), atol=1e-6)
    assert ok == want.pose_valid
    with pytest.raises(InputError, match="indices"):
        ensure_pose_targets(tmp_path / "poses", models_dir, base, [1, 2], str(scenes))
    with pytest.raises(InputError, match="model.pose"):
        tiny_config(1, scenes, loss__lambda_p=1.0, loss__pose_teacher=str(models_dir),
                    data__pose_targets=str(tmp_path / "p"))
    with pytest.raises(InputError, match="PoseNet alone"):  # L_p beside the flow terms would go unused
        tiny_config(1, scenes, model__pose="posenet", loss__lambda_p=1.0, loss__pose_teacher=str(models_dir),
                    data__pose_targets=str(tmp_path / "p"))

    cfg = default_config(1, pose="posenet")
    cfg.data.root, cfg.data.size, cfg.data.batch, cfg.data.workers = str(scenes), list(SIZE), 2, 0
    cfg.model.flow_iters, cfg.log_every, cfg.val_every, cfg.ckpt_every, cfg.threads, cfg.steps = 1, 1, 0, 0, 1, 2
    for k in ("lambda_f", "lambda_s", "lambda_d", "lambda_r"):
        setattr(cfg.loss, k, 0.0)
    cfg.loss.lambda_p, cfg.loss.pose_teacher, cfg.data.pose_targets = 1.0, str(models_dir), str(tmp_path / "run_poses")
    cfg.validate()
    model = StageModel(cfg)
    ds = PairDataset(base, [1, 4], cfg.data, train=True, seed=0, poses=targets)
    batch = default_collate([ds[(0, 0)], ds[(1, 0)]])
    batch.pop("index")
    out = model(batch)
    assert set(out) == {"L_p", "loss"} and float(out["L_p"].detach()) > 0
    out["loss"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.pose.parameters())
    assert all(p.grad is None for n in ("flow", "depth", "rfm") for p in getattr(model, n).parameters())
    train(cfg, tmp_path / "run")
    rows = read_log(tmp_path / "run" / "log.jsonl")
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["L_p"]) for r in rows)
    run_targets = PoseTargets(tmp_path / "run_poses")
    # the fresh PoseNet started at the targets' median, in units of their spread (saved with it)
    train_idx, _ = split_indices(len(base), cfg.data.val_count)
    centre, spread = run_targets.prior(train_idx)
    saved = load_checkpoint(tmp_path / "run" / "last.ckpt")["nets"]["pose"]["state_dict"]
    assert bool(saved["prior_set"])
    np.testing.assert_allclose(saved["out_bias"].numpy()[0], centre, rtol=1e-6)
    np.testing.assert_allclose(saved["out_scale"].numpy()[0], spread, rtol=1e-6)
    assert np.all(spread > 0) and not np.allclose(centre, 0)


def test_a_teacher_cache_of_a_smaller_size_serves_a_larger_run(scenes, tmp_path):
    """data.teacher_size: a cache made on a 64x128 run's canvas serves a 96x192 run. A sample's teacher
    flows are the cached canvas flows resized to the run's canvas, values scaled by the same factors
    (x and y apart: the canvases differ in aspect), then cropped as the images are; without the key
    the other canvas is refused, and a run with it trains on the resized flows."""
    from effiscene.runtime.backends import resize_flow
    from effiscene.train.checkpoint import save_checkpoint
    from effiscene.train.stages import build_nets
    from effiscene.train.teacher import crop_canvas, ensure_teacher_cache

    teacher_cfg = tiny_config(1, scenes)
    torch.manual_seed(3)
    tnets = build_nets(teacher_cfg.model)
    with torch.no_grad():
        for p in tnets["flow"].parameters():
            p.add_(0.05 * torch.randn_like(p))
    ckpt = save_checkpoint(tmp_path / "teacher.ckpt", nets=tnets, config=teacher_cfg, step=1)
    base = open_dataset(scenes)
    small = crop_canvas((64, 128), 1.1)
    cache = ensure_teacher_cache(tmp_path / "cache", ckpt, base, list(range(len(base))), small, str(scenes), batch=2)
    cfg = tiny_config(1, scenes, model__flow_kind="fast", loss__lambda_d=0.0, loss__lambda_f=0.0, loss__lambda_s=0.0,
                      loss__lambda_t=1.0, loss__teacher=str(ckpt), data__teacher_cache=str(tmp_path / "cache"),
                      data__size=[96, 192], steps=2)
    with pytest.raises(InputError, match="canvas"):  # no teacher_size: the other canvas is refused
        PairDataset(base, [0, 1], cfg.data, train=True, seed=0, teacher=cache)[(1, 2)]
    cfg.data.teacher_size = [64, 128]
    item = PairDataset(base, [0, 1], cfg.data, train=True, seed=0, teacher=cache)[(1, 2)]
    aug = augment_params(np.random.default_rng([0, 2, 1]), cfg.data, base[1].hw, (96, 192))
    big = tuple(aug["resize"])
    assert big == crop_canvas((96, 192), 1.1) == (106, 211) and small == (70, 141)
    (oy, ox), (H, W) = aug["crop"], (96, 192)
    full = np.asarray(cache.flows[cache.row[1]], dtype=np.float32)
    want = resize_flow(full[:2].transpose(1, 2, 0), big)[oy : oy + H, ox : ox + W].transpose(2, 0, 1)
    assert item["teacher_fw"].shape == (2, 96, 192)
    np.testing.assert_allclose(item["teacher_fw"].numpy(), want, atol=1e-5)
    u_ratio = float(np.abs(want[0]).mean()) / float(np.abs(full[0]).mean())
    assert u_ratio == pytest.approx(211 / 141, rel=0.1)  # values scaled up with the canvas
    train(cfg, tmp_path / "run")
    rows = read_log(tmp_path / "run" / "log.jsonl")
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["L_t"]) for r in rows)
    with pytest.raises(InputError, match="teacher_size"):
        tiny_config(1, scenes, data__teacher_size=[0, 128]).validate()
