"""The torch side: model shapes and determinism, a tiny training run, ONNX export with parity and metadata."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is not installed (pip install moma-rt[train])")

from moma_rt.contract import KEY_CONTRACT, KEY_SLOTS, ModelInfo  # noqa: E402
from moma_rt.export.model import MaskedPoseAutoencoder, ModelConfig  # noqa: E402
from moma_rt.slots import default_slots  # noqa: E402


TINY = "tests/data/tiny_config.json"


def _inputs(b=2, w=8, s=62, seed=0, fill=True):
    """Unit quaternions everywhere (model v2: unobserved tokens carry a fill), or zeros where unobserved."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, w, s, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    mask = (torch.rand(b, w, s, generator=g) > 0.3).float()
    static = torch.randn(b, s, 4, generator=g) * 0.1
    return (q if fill else q * mask[..., None]), mask, static


@pytest.mark.parametrize("attention", ["full", "factorized"])
def test_model_is_deterministic_and_outputs_unit_quaternions(attention):
    model = MaskedPoseAutoencoder(ModelConfig(window=8, d_model=16, layers=2, heads=2, attention=attention))
    model.train()  # no dropout by default, so train mode is deterministic too: masks are inputs
    x = _inputs()
    a, b = model(*x), model(*x)
    assert a.shape == (2, 8, 62, 4)
    assert torch.equal(a, b)
    torch.testing.assert_close(a.norm(dim=-1), torch.ones(2, 8, 62), atol=1e-5, rtol=0)
    # Shorter windows (a clip shorter than W) work.
    q, mask, static = x
    assert model(q[:, :3], mask[:, :3], static).shape == (2, 3, 62, 4)


def test_v1_masked_tokens_ignore_their_input():
    model = MaskedPoseAutoencoder(ModelConfig(window=8, d_model=16, layers=1, heads=2, residual=False)).eval()
    q, mask, static = _inputs(fill=False)
    garbage = q + (1 - mask)[..., None] * 5.0  # junk where unobserved
    torch.testing.assert_close(model(q, mask, static), model(garbage, mask, static))


def test_untrained_residual_model_returns_its_input():
    """Model v2 starts as the heuristic it is given: no correction until training learns one."""
    model = MaskedPoseAutoencoder(ModelConfig(window=8, d_model=16, layers=2, heads=2)).eval()
    q, mask, static = _inputs()
    out = model(q, mask, static)
    torch.testing.assert_close(out, q, atol=1e-6, rtol=0)
    # Any change of its weights makes it a correction on top of the input, still unit quaternions.
    torch.nn.init.normal_(model.head.weight, std=0.1)
    out = model(q, mask, static)
    assert not torch.allclose(out, q, atol=1e-3)
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(2, 8, 62), atol=1e-5, rtol=0)


def test_bad_attention_mode():
    with pytest.raises(ValueError, match="attention"):
        MaskedPoseAutoencoder(ModelConfig(attention="sparse"))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, data):
    from moma_rt.export.train import TrainConfig, train
    out = tmp_path_factory.mktemp("tiny")
    cfg = TrainConfig.load(TINY)
    ckpt = train(cfg, out, data, log=lambda *_: None)
    return out, ckpt


def test_tiny_training_writes_a_complete_checkpoint(tiny_run):
    out, ckpt = tiny_run
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    for key in ("model", "optimizer", "config", "model_config", "slots", "data_summary", "split", "step"):
        assert key in ck, key
    assert ck["step"] == 6
    assert ck["data_summary"]["clips_train"] > 0 and ck["data_summary"]["characters_held_out"]
    log = [json.loads(line) for line in (out / "train.log").read_text().splitlines()]
    assert any("validation" in r for r in log)
    assert np.isfinite(ck["validation"]["total"])


def test_the_dataset_cache_keeps_each_rigs_rest_pose(tiny_run):
    """The cached rig tables carry each rig's rest pose as slot rotations (served spine links bend about it):
    unit quaternions, not the T-pose for a Mixamo rig (its spine curves at rest), and the sampler's batches
    carry the target rig's."""
    from moma_rt import quat
    from moma_rt.export.batches import MaskConfig, Sampler
    from moma_rt.export.data import load_dataset
    cached, _ = tiny_run
    ds = load_dataset(next((cached / "cache").glob("dataset_*.npz")))
    rests = np.stack([r.rest for r in ds.rigs.values()])
    assert rests.shape[1:] == (62, 4)
    np.testing.assert_allclose(np.linalg.norm(rests, axis=-1), 1.0, atol=1e-5)
    spine1 = default_slots().index("spine1")
    mixamo = [r for k, r in ds.rigs.items() if "mixamo" in k.lower() and r.present[spine1]]
    assert mixamo and max(float(quat.angle(r.rest[spine1].astype(np.float64))) for r in mixamo) > 0.05
    batch = Sampler(ds, 8, MaskConfig(), seed=0).sample(4)
    tables = np.stack([r.rest for r in ds.train_rigs()])
    assert all(any(np.array_equal(b, t) for t in tables) for b in batch.target_rest)


def test_training_resumes_from_its_checkpoint(tiny_run, data):
    from moma_rt.export.train import TrainConfig, train
    out, ckpt = tiny_run
    cfg = TrainConfig.load(TINY)
    cfg.max_steps = 8
    train(cfg, out, data, log=lambda *_: None)
    assert torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)["step"] == 8


def test_an_interrupted_run_gives_the_uninterrupted_model(tiny_run, data, tmp_path):
    """Stopped at step 3 and resumed to 6, a run ends with the weights of one that ran 6 steps at once."""
    import shutil
    from moma_rt.export.train import TrainConfig, train
    cached, _ = tiny_run
    runs = {}
    for name, stops in (("straight", [6]), ("interrupted", [3, 6])):
        out = tmp_path / name
        shutil.copytree(cached / "cache", out / "cache")  # the same dataset, not read again
        for stop in stops:
            cfg = TrainConfig.load(TINY)
            train(cfg, out, data, log=lambda *_: None, max_steps=stop)
        runs[name] = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)
    a, b = runs["straight"], runs["interrupted"]
    assert a["step"] == b["step"] == 6
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    assert a["validation"] == b["validation"]


def test_export_with_parity_and_metadata(tiny_run, tmp_path):
    import onnxruntime as ort
    from moma_rt.export.onnx import export_onnx
    _, ckpt = tiny_run
    out = tmp_path / "tiny.onnx"
    rep = export_onnx(ckpt, out, log=lambda *_: None)
    assert rep["max_abs_difference"] <= 1e-4 and rep["parity_inputs"] == "real"
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    info = ModelInfo.from_metadata(meta, str(out))
    assert info.window == 8 and info.fps == 30.0 and info.attention == "factorized"
    assert info.slots.names == default_slots().names
    assert meta[KEY_CONTRACT] == "2" and json.loads(meta[KEY_SLOTS])["version"] == "1"
    # Model v2: the fill's mean pose travels with the model, and its cost per frame is recorded.
    assert info.fills_input and info.mean_local_array().shape == (62, 4)
    np.testing.assert_allclose(np.linalg.norm(info.mean_local_array(), axis=-1), 1.0, atol=1e-6)
    assert info.flops_per_frame > 0 and rep["flops_per_frame"] == pytest.approx(info.flops_per_frame)
    assert info.training["non_commercial"] is True and "bandai" in info.training["licences"]
    # Dynamic batch and window.
    q, mask, static = (t.numpy() for t in _inputs(b=3, w=5))
    assert sess.run(None, {"rotations": q, "source_mask": mask, "target_static": static})[0].shape == (3, 5, 62, 4)


def test_export_refuses_on_parity_failure(tiny_run, tmp_path):
    from moma_rt.export.onnx import ParityError, export_onnx
    _, ckpt = tiny_run
    out = tmp_path / "never.onnx"
    with pytest.raises(ParityError, match="nothing written"):
        export_onnx(ckpt, out, tolerance=-1.0, log=lambda *_: None)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_export_cli_exit_codes(tiny_run, tmp_path):
    from moma_rt.export.onnx import main
    _, ckpt = tiny_run
    assert main([str(tmp_path / "missing.pt")]) == 2
    assert main([str(ckpt), "-o", str(tmp_path / "x.onnx"), "--tolerance", "-1"]) == 1
    assert not (tmp_path / "x.onnx").exists()
    assert main([str(ckpt), "-o", str(tmp_path / "ok.onnx")]) == 0 and (tmp_path / "ok.onnx").is_file()


def test_full_attention_exports_too(tmp_path):
    from moma_rt.export.onnx import export_onnx
    from moma_rt.export.train import TrainConfig
    cfg = TrainConfig.load(TINY)
    cfg.model.attention = "full"
    cfg.model.num_slots = 62
    model = MaskedPoseAutoencoder(cfg.model)
    ckpt = tmp_path / "full.pt"
    torch.save({"model": model.state_dict(), "model_config": cfg.model.to_dict(), "config": cfg.to_dict(),
                "slots": default_slots().to_json(), "data_summary": {}, "split": {}, "step": 0}, ckpt)
    rep = export_onnx(ckpt, tmp_path / "full.onnx", log=lambda *_: None)
    assert rep["max_abs_difference"] <= 1e-4


def test_served_loss_ignores_the_output_on_observed_slots():
    """loss_on="served": the loss scores what the runtime serves, so the network's output where a slot
    was observed (the runtime keeps the input there) cannot change it; on unobserved slots it does."""
    from moma_rt.export.train import losses, served
    q, mask, static = _inputs(b=2, w=6, s=62, seed=3)
    truth = q.clone()
    b, w, s = mask.shape
    # A two-joint chain per slot is enough for the FK term: joint j hangs off slot j.
    j = 8
    batch = {"rotations": q, "source_mask": mask, "truth": truth,
             "bones": torch.full((b, j, 3), 0.1), "bone_slot": torch.arange(j).expand(b, j).clone(),
             "path": torch.tril(torch.ones(j, j)).expand(b, j, j).clone(),
             "joint_weight": torch.ones(b, j), "slot_weight": torch.ones(b, s)}
    g = torch.Generator().manual_seed(4)
    pred = torch.randn(b, w, s, 4, generator=g)
    pred = pred / pred.norm(dim=-1, keepdim=True)
    other = torch.where(mask.unsqueeze(-1) > 0, -pred.roll(1, dims=1), pred)  # differs only where observed
    a = losses(served(pred, batch), batch, 0.5)["total"]
    c = losses(served(other, batch), batch, 0.5)["total"]
    assert torch.allclose(a, c)
    raw = losses(pred, batch, 0.5)["total"]
    assert float(a) < float(raw)  # observed slots are exact once served
    moved = torch.where(mask.unsqueeze(-1) > 0, pred, pred.roll(1, dims=1))  # differs where unobserved
    assert not torch.allclose(losses(served(moved, batch), batch, 0.5)["total"], a)


def test_attention_heads_match_the_reshaped_layout():
    """Heads sliced off the last axis give the numbers of the usual (3, heads, d/heads) reshape and
    permute, so checkpoints written before the slicing load unchanged."""
    import math
    from moma_rt.export.model import Attention
    torch.manual_seed(0)
    att = Attention(24, 3, 0.0).eval()
    x = torch.randn(5, 7, 24)
    n, length, d = x.shape
    qkv = att.qkv(x).reshape(n, length, 3, 3, d // 3).permute(2, 0, 3, 1, 4)
    w = torch.softmax(qkv[0] @ qkv[1].transpose(-1, -2) / math.sqrt(d // 3), dim=-1)
    ref = att.out((w @ qkv[2]).transpose(1, 2).reshape(n, length, d))
    torch.testing.assert_close(att(x), ref, atol=1e-6, rtol=0)


def test_served_gaps_loss_scores_only_slots_absent_from_the_whole_window():
    """loss_on="served_gaps": a slot observed in some frame of the window is served as its input (the
    temporal interpolation) in every frame, so the network's output there cannot change the loss; a slot
    absent from every frame still counts."""
    from moma_rt.export.train import losses, served_output
    q, _, _ = _inputs(b=2, w=6, s=62, seed=5)
    b, w, s = q.shape[:3]
    mask = torch.ones(b, w, s)
    mask[:, 2:4, 10] = 0.0   # a per-frame gap of slot 10
    mask[:, :, 20] = 0.0     # slot 20 absent from the whole window
    j = 30
    batch = {"rotations": q, "source_mask": mask, "truth": q.clone(),
             "bones": torch.full((b, j, 3), 0.1), "bone_slot": torch.arange(j).expand(b, j).clone(),
             "path": torch.tril(torch.ones(j, j)).expand(b, j, j).clone(),
             "joint_weight": torch.ones(b, j), "slot_weight": torch.ones(b, s)}
    pred = q.clone()
    gap = pred.clone()
    gap[:, 2:4, 10] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    absent = pred.clone()
    absent[:, :, 20] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    score = {k: float(losses(served_output(p, batch, "served_gaps"), batch, 0.5)["total"])
             for k, p in (("exact", pred), ("gap", gap), ("absent", absent))}
    assert score["exact"] == pytest.approx(0.0, abs=1e-6)
    assert score["gap"] == pytest.approx(score["exact"], abs=1e-7)
    assert score["absent"] > 1e-3
    # The "served" loss does score the per-frame gap.
    assert float(losses(served_output(gap, batch, "served"), batch, 0.5)["total"]) > 1e-4


def test_served_fill_loss_ignores_the_slots_the_runtime_serves_as_the_fill():
    """loss_on="served_fill": a foot the window never observes is served as its input (the heuristic fill),
    and an absent neck between an observed spine2 and head at rest under spine2, as the runtime serves them
    (fills.served_as_fill, served_at_rest), so the network's output there cannot change the loss; an absent
    clavicle is still the network's, and per-frame gaps are served as under "served_gaps"."""
    from moma_rt.export.train import losses, served_output
    from moma_rt.slots import default_slots
    slots = default_slots()
    foot, neck, clavicle = slots.index("foot_l"), slots.index("neck"), slots.index("clavicle_l")
    q, _, _ = _inputs(b=2, w=6, s=62, seed=6)
    b, w, s = q.shape[:3]
    mask = torch.ones(b, w, s)
    mask[:, :, foot] = 0.0
    mask[:, :, neck] = 0.0
    mask[:, :, clavicle] = 0.0
    mask[:, 1:3, 5] = 0.0
    j = s
    batch = {"rotations": q, "source_mask": mask, "truth": q.clone(),
             "bones": torch.full((b, j, 3), 0.1), "bone_slot": torch.arange(j).expand(b, j).clone(),
             "path": torch.tril(torch.ones(j, j)).expand(b, j, j).clone(),
             "joint_weight": torch.ones(b, j), "slot_weight": torch.ones(b, s)}
    wrong = torch.tensor([0.0, 1.0, 0.0, 0.0])

    def score(slot, loss_on, frames=slice(None)):
        p = q.clone()
        p[:, frames, slot] = wrong
        return float(losses(served_output(p, batch, loss_on), batch, 0.5)["total"])

    exact = score(0, "served_fill", slice(0, 0))  # the rest neck is not the truth: a fixed part of the loss
    assert score(foot, "served_fill") == pytest.approx(exact, abs=1e-6)
    assert score(foot, "served_gaps") > 1e-3  # the old loss did score the network's foot
    assert score(neck, "served_fill") == pytest.approx(exact, abs=1e-6)
    assert score(clavicle, "served_fill") > exact + 1e-3
    assert score(5, "served_fill", slice(1, 3)) == pytest.approx(exact, abs=1e-6)
    out = served_output(q.clone(), batch, "served_fill")
    torch.testing.assert_close(out[:, :, neck], out[:, :, slots.index("spine2")])


def test_served_fill_serves_missing_spine_links_between_the_spine_and_neck():
    """loss_on="served_fill" with spine1 and spine2 absent from the window (spine and neck observed): both are
    served as the runtime serves them (fills.spine_links_between, about the batch's ``target_rest``, the
    target rigs' rest poses; without it the canonical T-pose), whatever the network outputs there; without
    the clavicles and at the T-pose that is the spine-to-neck slerp at a third and two thirds."""
    from moma_rt.fills import spine_links_between
    from moma_rt import quat
    from moma_rt.export.train import served_output
    from moma_rt.slots import default_slots
    slots = default_slots()
    sp, s1, s2, neck = (slots.index(n) for n in ("spine", "spine1", "spine2", "neck"))
    q, _, _ = _inputs(b=2, w=6, s=62, seed=7)
    mask = torch.ones(q.shape[:3])
    mask[:, :, [s1, s2]] = 0.0
    batch = {"rotations": q, "source_mask": mask}
    p = q.clone()
    p[:, :, [s1, s2]] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    out = served_output(p, batch, "served_fill").numpy()
    want = spine_links_between(q.numpy(), np.ones((2, 1, 62), dtype=bool) & (mask.numpy()[:, :1] > 0), slots)
    for i in (s1, s2):
        np.testing.assert_allclose(quat.standardize(out[:, :, i]), quat.standardize(want[:, :, i]), atol=1e-5)
    np.testing.assert_array_equal(out[:, :, sp], q[:, :, sp].numpy())
    rest = quat.normalize(quat.identity((2, 62)) + 0.2 * np.random.default_rng(3).normal(size=(2, 62, 4)))
    out = served_output(p, dict(batch, target_rest=torch.from_numpy(rest.astype(np.float32))), "served_fill").numpy()
    want = spine_links_between(q.numpy(), np.ones((2, 1, 62), dtype=bool) & (mask.numpy()[:, :1] > 0), slots,
                               None, rest[:, None].astype(np.float32))
    for i in (s1, s2):
        np.testing.assert_allclose(quat.standardize(out[:, :, i]), quat.standardize(want[:, :, i]), atol=1e-5)
    assert quat.angle(quat.mul(quat.conj(out[:, :, s2]), served_output(p, batch, "served_fill").numpy()[:, :, s2])).max() > 1e-3
    mask[:, :, slots.index("clavicle_l")] = 0.0
    out = served_output(p, {"rotations": q, "source_mask": mask}, "served_fill").numpy()
    for i, share in ((s1, 1 / 3), (s2, 2 / 3)):
        want = quat.slerp(q[:, :, sp].numpy(), q[:, :, neck].numpy(), share)
        np.testing.assert_allclose(quat.standardize(out[:, :, i]), quat.standardize(want), atol=1e-5)


def test_a_fine_tune_starts_from_the_given_weights(tiny_run, data, tmp_path):
    """init_from: the run starts from another checkpoint's weights and fill; its step-0 validation is the
    starting model's, and a checkpoint of another model size is refused."""
    from moma_rt.export.train import TrainConfig, train
    import shutil
    cached, ckpt = tiny_run
    out = tmp_path / "ft"
    shutil.copytree(cached / "cache", out / "cache")
    cfg = TrainConfig.load(TINY)
    cfg.init_from = str(ckpt)
    cfg.max_steps = 2
    cfg.loss_on = "served_gaps"
    train(cfg, out, data, log=lambda *_: None)
    start = torch.load(ckpt, map_location="cpu", weights_only=False)
    done = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert done["step"] == 2
    assert done["mean_local"] == start["mean_local"]
    assert done["init_from"]["step"] == start["step"] and done["init_from"]["path"] == str(ckpt)
    first = json.loads((out / "train.log").read_text().splitlines()[0])
    assert first["step"] == 0 and np.isfinite(first["validation"]["total"])
    cfg.model.d_model = 32
    shutil.copytree(cached / "cache", tmp_path / "other" / "cache")
    with pytest.raises(ValueError, match="init_from"):
        train(cfg, tmp_path / "other", data, log=lambda *_: None)


def test_refresh_mean_local_recomputes_the_fill_statistic_from_the_training_clips(data, tmp_path):
    """``moma-train --refresh-mean-local``: a checkpoint whose stored mean is stale (here the head's turned by
    10 degrees) gets the training clips' mean under the current frames back, every other entry untouched, and
    records how far each slot's mean moved. Two real clips (Bandai, Xbot's glTF clips) stand for the data."""
    from moma_rt import quat
    from moma_rt.export.data import build_dataset, default_split
    from moma_rt.export.train import main as train_main
    from moma_rt.fills import mean_local_rotations

    small = tmp_path / "data"
    for rel in ("motions/bandai-1/data/dataset-1_walk_normal_001.bvh", "characters/mixamo/Xbot.glb"):
        (small / rel).parent.mkdir(parents=True, exist_ok=True)
        (small / rel).symlink_to(data / rel)
    slots = default_slots()
    ds = build_dataset(small, 30.0, default_split(), log=lambda *_: None)
    clips = ds.train_clips()
    assert len(clips) >= 2
    want = mean_local_rotations([c.rotations for c in clips], [c.present for c in clips], slots)
    head = slots.index("head")
    stale = want.copy()
    stale[head] = quat.mul(want[head], quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(10.0)))
    ckpt = tmp_path / "model.pt"
    torch.save({"mean_local": stale.tolist(), "split": default_split().to_dict(), "config": {"fps": 30.0},
                "step": 7, "model": {"w": torch.zeros(2)}}, ckpt)
    assert train_main(["--refresh-mean-local", str(ckpt), "--data", str(small)]) == 0
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    np.testing.assert_allclose(np.asarray(ck["mean_local"]), want, atol=1e-12)
    assert ck["step"] == 7 and torch.equal(ck["model"]["w"], torch.zeros(2))
    assert ck["mean_local_refreshed"]["moved_degrees"] == {"head": pytest.approx(10.0, abs=1e-3)}
    assert ck["mean_local_refreshed"]["train_clips"] == len(clips)
    assert not list(tmp_path.glob(".model.pt*"))  # written atomically, no temporary left
    assert train_main(["--refresh-mean-local", str(tmp_path / "absent.pt"), "--data", str(small)]) == 2


def test_fit_finger_coupling_writes_the_training_clips_coupling_into_the_checkpoint(data, tmp_path):
    """``moma-train --fit-finger-coupling``: the checkpoint gets the coupling fitted on its split's training
    clips with its own mean pose as the prior, every other entry untouched; data without a whole finger is
    refused with exit 2 and the checkpoint left as it was. Xbot's glTF clips (whole fingers) and a Bandai
    clip (none) stand for the data."""
    from moma_rt.export.data import build_dataset, default_split
    from moma_rt.export.train import main as train_main
    from moma_rt.fills import coupling_to_json, fit_finger_coupling, mean_local_rotations

    small = tmp_path / "data"
    for rel in ("motions/bandai-1/data/dataset-1_walk_normal_001.bvh", "characters/mixamo/Xbot.glb"):
        (small / rel).parent.mkdir(parents=True, exist_ok=True)
        (small / rel).symlink_to(data / rel)
    slots = default_slots()
    clips = build_dataset(small, 30.0, default_split(), log=lambda *_: None).train_clips()
    mean = mean_local_rotations([c.rotations for c in clips], [c.present for c in clips], slots)
    want = coupling_to_json(fit_finger_coupling([c.rotations for c in clips], [c.present for c in clips], slots,
                                                mean), slots)
    assert len(want) == 30  # ten whole fingers, three pairs each
    ckpt = tmp_path / "model.pt"
    torch.save({"mean_local": mean.tolist(), "split": default_split().to_dict(), "config": {"fps": 30.0},
                "step": 7, "model": {"w": torch.zeros(2)}}, ckpt)
    assert train_main(["--fit-finger-coupling", str(ckpt), "--data", str(small)]) == 0
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert ck["finger_coupling"] == want
    assert ck["step"] == 7 and torch.equal(ck["model"]["w"], torch.zeros(2)) and ck["mean_local"] == mean.tolist()
    assert all("Xbot" in k for k in ck["finger_coupling_fitted"]["train_clips"])
    assert not list(tmp_path.glob(".model.pt*"))
    bandai = tmp_path / "bandai"
    rel = "motions/bandai-1/data/dataset-1_walk_normal_001.bvh"
    (bandai / rel).parent.mkdir(parents=True)
    (bandai / rel).symlink_to(data / rel)
    torch.save({"mean_local": mean.tolist(), "split": default_split().to_dict(), "config": {"fps": 30.0},
                "step": 7, "model": {"w": torch.zeros(2)}}, ckpt)
    assert train_main(["--fit-finger-coupling", str(ckpt), "--data", str(bandai)]) == 2
    assert "finger_coupling" not in torch.load(ckpt, map_location="cpu", weights_only=False)


def test_fit_rest_deviation_writes_the_mean_pose_about_each_rigs_rest_into_the_checkpoint(data, tmp_path):
    """``moma-train --fit-rest-deviation``: the checkpoint gets the training clips' mean local rotations about
    their own rigs' rest (fills.rest_deviation_rotations), the rest untouched; the export carries it into the
    model's metadata, where the runtime reads it. Xbot's glTF clips stand for the data."""
    from moma_rt import quat
    from moma_rt.canonical import canonical_rig
    from moma_rt.export.data import build_dataset, default_split
    from moma_rt.export.train import main as train_main
    from moma_rt.fills import rest_deviation_rotations
    from moma_rt.io import load_character

    small = tmp_path / "data"
    rel = "characters/mixamo/Xbot.glb"
    (small / rel).parent.mkdir(parents=True, exist_ok=True)
    (small / rel).symlink_to(data / rel)
    slots = default_slots()
    ds = build_dataset(small, 30.0, default_split(), log=lambda *_: None)
    clips = ds.train_clips()
    xbot = load_character(small / rel)
    rest = canonical_rig(xbot.skeleton, deform_joints=xbot).rest_slot_rotations
    assert {c.rig_key for c in clips} == set(ds.rigs)  # one rig, its table's rest the character's own
    np.testing.assert_allclose(next(iter(ds.rigs.values())).rest, rest, atol=1e-6)
    want = rest_deviation_rotations([c.rotations for c in clips], [c.present for c in clips],
                                    [rest] * len(clips), slots)
    ckpt = tmp_path / "model.pt"
    torch.save({"mean_local": [[1.0, 0.0, 0.0, 0.0]] * slots.num_slots, "split": default_split().to_dict(),
                "config": {"fps": 30.0}, "step": 7, "model": {"w": torch.zeros(2)}}, ckpt)
    assert train_main(["--fit-rest-deviation", str(ckpt), "--data", str(small)]) == 0
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    np.testing.assert_allclose(np.asarray(ck["rest_deviation"]), want, atol=1e-5)
    assert ck["step"] == 7 and torch.equal(ck["model"]["w"], torch.zeros(2))
    finger = np.array([k == "finger" for k in slots.kinds])
    assert quat.angle(np.asarray(ck["rest_deviation"])[finger]).max() > 0.05  # Xbot's clips move the fingers


def test_export_carries_the_checkpoints_rest_deviation_into_the_metadata(tiny_run, tmp_path):
    import onnx

    from moma_rt import quat
    from moma_rt.export.onnx import export_onnx

    _, ckpt = tiny_run
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    assert len(ck["rest_deviation"]) == 62  # a training run fits it on its clips
    deviation = quat.normalize(quat.identity((62,)) + 0.1 * np.random.default_rng(1).normal(size=(62, 4)))
    ck["rest_deviation"] = deviation.tolist()
    path = tmp_path / "dev.pt"
    torch.save(ck, path)
    out = tmp_path / "dev.onnx"
    export_onnx(path, out, log=lambda *_: None)
    info = ModelInfo.from_metadata({p.key: p.value for p in onnx.load(str(out)).metadata_props})
    np.testing.assert_allclose(info.rest_deviation_array(), deviation, atol=1e-7)


def test_a_config_with_finger_coupling_trains_on_it_and_keeps_it_in_the_checkpoint(data, tmp_path):
    """``finger_coupling: true``: the run fits the coupling on its training clips (with its mean pose) at the
    start, its batches are filled with it, and the checkpoint keeps it for the export. Xbot's glTF clips
    (whole fingers) and a Bandai clip stand for the data."""
    from moma_rt.export.batches import Sampler
    from moma_rt.export.train import TrainConfig, prepare_dataset, train
    from moma_rt.fills import coupling_from_json, coupling_to_json, fit_finger_coupling

    small = tmp_path / "data"
    for rel in ("motions/bandai-1/data/dataset-1_walk_normal_001.bvh", "characters/mixamo/Xbot.glb"):
        (small / rel).parent.mkdir(parents=True, exist_ok=True)
        (small / rel).symlink_to(data / rel)
    cfg = TrainConfig.load(TINY)
    cfg.finger_coupling, cfg.max_steps, cfg.limit_per_group = True, 2, None
    train(cfg, tmp_path / "run", small, log=lambda *_: None)
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    ds = prepare_dataset(cfg, small, tmp_path / "run" / "cache", lambda *_: None)
    clips = ds.train_clips()
    slots = default_slots()
    want = fit_finger_coupling([c.rotations for c in clips], [c.present for c in clips], slots,
                               np.asarray(ck["mean_local"]))
    assert len(want) == 30 and ck["finger_coupling"] == coupling_to_json(want, slots)
    # A sampler given it fills with it: the same seed draws the same windows and masks, and the inputs differ
    # only on finger slots the masks hide.
    mean = np.asarray(ck["mean_local"])
    coupled = Sampler(ds, 8, cfg.masks, False, None, 3, True, mean,
                      coupling_from_json(ck["finger_coupling"], slots)).sample(32)
    plain = Sampler(ds, 8, cfg.masks, False, None, 3, True, mean).sample(32)
    np.testing.assert_array_equal(coupled.source_mask, plain.source_mask)
    moved = np.abs(coupled.rotations - plain.rotations).max(axis=-1) > 1e-4
    fingers = np.array([k == "finger" for k in slots.kinds])
    assert moved.any() and not moved[..., ~fingers].any() and not (moved & (coupled.source_mask > 0)).any()


def test_export_carries_the_checkpoints_finger_coupling_into_the_metadata(tiny_run, tmp_path):
    import onnx

    from moma_rt.export.onnx import export_onnx
    from moma_rt.fills import coupling_from_json

    _, ckpt = tiny_run
    ck = torch.load(ckpt, map_location="cpu", weights_only=False)
    coupling = {"index2_l<index1_l": [[0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.5], [0.0, 0.0, 0.25]]}
    ck["finger_coupling"] = coupling
    with_coupling = tmp_path / "coupled.pt"
    torch.save(ck, with_coupling)
    out = tmp_path / "coupled.onnx"
    export_onnx(with_coupling, out, log=lambda *_: None)
    info = ModelInfo.from_metadata({p.key: p.value for p in onnx.load(str(out)).metadata_props})
    assert info.finger_coupling == coupling
    np.testing.assert_allclose(info.coupling()[(default_slots().index("index2_l"), default_slots().index("index1_l"))],
                               np.asarray(coupling["index2_l<index1_l"]))
    plain = tmp_path / "plain.onnx"
    export_onnx(ckpt, plain, log=lambda *_: None)
    assert ModelInfo.from_metadata({p.key: p.value for p in onnx.load(str(plain)).metadata_props}
                                   ).coupling() is None


def test_the_shipped_checkpoint_holds_the_fill_statistic_of_the_current_frames(data):
    """The shipped model's mean local rotations are those of its training clips under today's canonical frames
    (refreshed at stop 27 after stop 23's frames moved the head's mean by 10 degrees), in the checkpoint and
    in the ONNX model's metadata alike."""
    import onnx

    from moma_rt.export.data import MODELS_DIR, build_dataset, default_split
    from moma_rt.fills import mean_local_rotations

    ck = torch.load(MODELS_DIR / "moma_default.pt", map_location="cpu", weights_only=False)
    meta = {p.key: p.value for p in onnx.load(str(MODELS_DIR / "moma_default.onnx")).metadata_props}
    ds = build_dataset(data, 30.0, default_split(), log=lambda *_: None)
    clips = ds.train_clips()
    want = mean_local_rotations([c.rotations for c in clips], [c.present for c in clips], default_slots())
    np.testing.assert_allclose(np.asarray(ck["mean_local"]), want, atol=1e-6)
    np.testing.assert_allclose(ModelInfo.from_metadata(meta).mean_local_array(), want, atol=1e-6)
    # And the finger coupling fitted on those clips with that mean pose (stop 29), in both files.
    from moma_rt.fills import coupling_to_json, fit_finger_coupling

    coupling = coupling_to_json(fit_finger_coupling([c.rotations for c in clips], [c.present for c in clips],
                                                    default_slots(), np.asarray(ck["mean_local"])), default_slots())
    assert set(ck["finger_coupling"]) == set(coupling) == set(ModelInfo.from_metadata(meta).finger_coupling)
    for key, m in coupling.items():
        np.testing.assert_allclose(ck["finger_coupling"][key], m, atol=1e-6)
        np.testing.assert_allclose(ModelInfo.from_metadata(meta).finger_coupling[key], m, atol=1e-6)
    # And the mean pose about each rig's own rest (stop 31), in both files.
    from moma_rt.export.train import _rest_deviation

    deviation = _rest_deviation(ds, clips, default_slots())
    np.testing.assert_allclose(np.asarray(ck["rest_deviation"]), deviation, atol=1e-6)
    np.testing.assert_allclose(ModelInfo.from_metadata(meta).rest_deviation_array(), deviation, atol=1e-6)
