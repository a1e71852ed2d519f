"""Training: one batch is overfitted, resume restores everything, checkpoints round-trip.

The training code runs on a tiny network (TINY: the same modules, layers and fused training ops as the
paper's size, ~50x fewer parameters); only the resume from the shipped weights needs the full one."""

import argparse
import copy
import csv
import json
import math

import h5py
import pytest
import torch

from model import checkpoint as ck
from model.commands import train as tr
from model.commands.ship import check_evaluation, ship
from model.data.hdf5 import write_record
from model.data.synth import make_pair
from model.geometry import essential_from_pose, normalize_essential, sampson_epipolar_distance
from model.loss import classification_loss, corrmamba_loss, virtual_correspondences
from model.network import CorrMamba, CorrMambaConfig, cancelling_parameters

# Width a multiple of 32 (the bf16 training GEMMs' tiles), two layers (the second takes the first's logits and
# residual as input channels), fewer clusters than points (the order-aware block pools).
TINY = {"width": 32, "layers": 2, "clusters": 16}


@pytest.fixture(scope="module")
def tiny_h5(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    paths = {}
    for name, seed, pairs in (("train", 11, 12), ("val", 12, 4)):
        p = d / f"{name}.h5"
        with h5py.File(p, "w") as f:
            for i in range(pairs):
                write_record(f, str(i), make_pair(seed, i, n_range=(60, 100), outlier_range=(0.3, 0.6)))
        paths[name] = str(p)
    return paths


def train_args(tiny_h5, out, steps, tiny=True, **kw):
    p = argparse.ArgumentParser()
    tr.add_arguments(p)
    argv = ["--data", tiny_h5["train"], "--val", tiny_h5["val"], "--out", str(out), "--steps", str(steps),
            "--batch", "4", "--max-n", "100", "--val-every", "1000", "--val-pairs", "4", "--threads", "2",
            "--no-bf16", "--init", str(out / "none.pt")] + (["--model-config", json.dumps(TINY)] if tiny else [])
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}"] + ([] if v is True else [str(v)])
    return p.parse_args(argv)


def test_class_balanced_bce_hand_computed():
    logits = torch.tensor([[0.0, 0.0, 0.0, 0.0]])
    labels = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    # log 2 for every entry: 0.5·log2 + 0.5·log2
    assert abs(float(classification_loss(logits, labels, None)) - 0.693147) < 1e-5
    logits = torch.tensor([[5.0, -5.0, -5.0, 5.0]])
    bal = float(classification_loss(logits, labels, None))
    # inlier term ~0, outlier term = mean(softplus(-5)·2, softplus(5)) / 1 over 3 outliers
    sp = torch.nn.functional.softplus
    expect = 0.5 * float(sp(torch.tensor(-5.0))) + 0.5 * float((2 * sp(torch.tensor(-5.0)) + sp(torch.tensor(5.0))) / 3)
    assert abs(bal - expect) < 1e-5


def test_virtual_points_lie_on_gt_epipolar_geometry():
    R = torch.linalg.matrix_exp(torch.tensor([[0, -0.2, 0.1], [0.2, 0, -0.3], [-0.1, 0.3, 0]], dtype=torch.float64))
    E = normalize_essential(essential_from_pose(R, torch.tensor([0.3, -0.1, 1.0], dtype=torch.float64)))[None]
    v = virtual_correspondences(E)
    assert v.shape == (1, 400, 4)
    assert sampson_epipolar_distance(v, E).max() < 1e-20


def test_geometric_loss_zero_for_gt_and_positive_for_wrong():
    R = torch.eye(3, dtype=torch.float64)[None]
    E = essential_from_pose(R, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    # (With R = I any pure translation is satisfied by p2 = p1, so the wrong model needs a rotation.)
    Rz = torch.linalg.matrix_exp(torch.tensor([[0, -0.3, 0], [0.3, 0, 0], [0, 0, 0]], dtype=torch.float64))[None]
    wrong = essential_from_pose(Rz, torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64))
    out_gt = {"logits": [torch.zeros(1, 10)], "essentials": [E]}
    out_bad = {"logits": [torch.zeros(1, 10)], "essentials": [wrong]}
    labels = torch.zeros(1, 10)
    _, p_gt = corrmamba_loss(out_gt, labels, E, None, beta=0.5)
    _, p_bad = corrmamba_loss(out_bad, labels, E, None, beta=0.5)
    assert p_gt["geo"] < 1e-12 < p_bad["geo"]


def one_batch(tiny_h5) -> dict:
    from model.data.dataset import collate_padded
    from model.training import datasets

    ds = datasets(tiny_h5["train"], 100, seed=0)
    return collate_padded([ds[i] for i in range(4)])


def batch_loss(model, batch, bf16: bool, seed: int = 123) -> float:
    """The classification loss in training mode, with the same Gumbel noise at every call (fixed seed)."""
    torch.manual_seed(seed)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = model(batch["x"], batch["side"], batch["mask"])
    return float(corrmamba_loss(out, batch["labels"], batch["E"], batch["mask"], beta=0.0)[0])


@pytest.mark.parametrize("bf16", [False, True])
def test_train_step_overfits_one_batch(tiny_h5, bf16):
    """fp32, and bf16 autocast (with its bf16 training GEMMs where the CPU has them): six of the trainer's steps
    on one batch take its loss, measured with the same noise before and after, below half (measured: 0.23-0.29
    of it over init seeds 0-2 in both; an update in the wrong direction or none leaves it near 1)."""
    from model.training import make_optimizer, train_step

    batch = one_batch(tiny_h5)
    torch.manual_seed(0)
    model = CorrMamba(CorrMambaConfig(**TINY)).train()
    opt = make_optimizer(model.parameters(), lr=3e-3)
    before = batch_loss(model, batch, bf16)
    for _ in range(6):
        _, parts = train_step(model, opt, batch, batch["side"], 0.0, bf16)
        assert parts["skipped"] == 0.0
    after = batch_loss(model, batch, bf16)
    assert after < 0.5 * before, (before, after)


def test_eval_after_fused_adam_steps_reads_the_new_weights(tiny_h5):
    """Fused Adam updates the parameters in place without bumping their version counters; the network's
    packed-weight caches key on them, so train_step bumps them itself. Validation inside `corrmamba train` is
    such an eval forward: it must see the current weights, as a fresh copy of the model does."""
    from model.training import make_optimizer, train_step

    batch = one_batch(tiny_h5)
    torch.manual_seed(0)
    model = CorrMamba(CorrMambaConfig(**TINY))
    opt = make_optimizer(model.parameters(), lr=1e-2, fused=True)

    def logits(m):
        m.eval()
        with torch.no_grad():
            return m(batch["x"], batch["side"], batch["mask"])["logits"][-1]

    first = logits(model)  # fills the caches
    for _ in range(2):
        train_step(model.train(), opt, batch, batch["side"], 0.0, False)
    now = logits(model)
    assert not torch.equal(now, first)
    assert torch.equal(now, logits(copy.deepcopy(model)))


def test_train_command_logs_every_step_and_validates(tiny_h5, tmp_path):
    tr.main(train_args(tiny_h5, tmp_path, 6, geo_after=3, log_every=1, json=True))
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    steps = [r for r in rows if r["loss"]]
    assert [int(r["step"]) for r in steps] == [1, 2, 3, 4, 5, 6]
    assert all(math.isfinite(float(r["loss"])) for r in steps)
    assert [float(r["geo"]) > 0 for r in steps] == [False] * 3 + [True] * 3  # the geometric loss from --geo-after
    (val,) = [r for r in rows if r["val_auc10"]]
    assert int(val["step"]) == 6 and 0.0 <= float(val["val_auc10"]) <= 100.0
    assert int(steps[-1]["sets_seen"]) == 6 * 4
    model, ckpt = ck.load_model(tmp_path / "best.pt")
    assert model.config == CorrMambaConfig(**TINY) and ckpt["step"] == 6


def test_train_command_rejects_a_config_it_cannot_continue(tiny_h5, tmp_path):
    tr.main(train_args(tiny_h5, tmp_path, 2))
    with pytest.raises(ValueError, match="differs from"):
        args = train_args(tiny_h5, tmp_path, 4, resume=True)
        args.model_config = {**TINY, "width": 64}
        tr.main(args)
    with pytest.raises(ValueError, match="unknown fields"):
        tr.model_config({"widht": 32})


def test_resume_restores_model_optimizer_and_step(tiny_h5, tmp_path):
    tr.main(train_args(tiny_h5, tmp_path, 4))
    a = ck.read_checkpoint(tmp_path / "last.pt")
    assert a["step"] == 4
    model, _ = ck.load_model(tmp_path / "last.pt")
    opt_state = a["optimizer"]["state"]
    # Adam keeps a state for every parameter but DiffPool's biases, which cancel in its softmax (no gradient).
    cancels = cancelling_parameters(model)
    trained = [n for n, _ in model.named_parameters() if n not in cancels]
    assert len(opt_state) == len(trained)
    with open(tmp_path / "log.csv", "a", newline="") as fh:  # rows of steps after last.pt (a crash)
        csv.writer(fh).writerow([5, 1.0] + [""] * 12)
    tr.main(train_args(tiny_h5, tmp_path, 6, resume=True, log_every=1))
    b = ck.read_checkpoint(tmp_path / "last.pt")
    assert b["step"] == 6
    steps = [int(r["step"]) for r in csv.DictReader(open(tmp_path / "log.csv")) if r["loss"]]
    assert steps[-2:] == [5, 6] and steps.count(5) == 1, steps
    starts = [int(r["step"]) for r in csv.DictReader(open(tmp_path / "log.csv"))
              if not r["loss"] and not r["val_auc10"]]
    assert starts == [0, 4], starts  # each run's start row
    # Resumed run continued from step 4's state: Adam's step counters advanced by exactly 2.
    sa, sb = a["optimizer"]["state"][0]["step"], b["optimizer"]["state"][0]["step"]
    assert float(sb) == float(sa) + 2


def test_compact_checkpoint_roundtrip(tmp_path):
    torch.manual_seed(0)
    m = CorrMamba(CorrMambaConfig(**TINY)).eval()
    path = ck.save_checkpoint(tmp_path / "w.pt", m, version="test", compact=True)
    m2, ckpt = ck.load_model(path)
    assert ckpt["version"] == "test"
    for (k, v), (_, v2) in zip(m.state_dict().items(), m2.state_dict().items(), strict=True):
        assert torch.allclose(v.float(), v2.float(), atol=1e-3 * max(1.0, float(v.float().abs().max()))), k
    torch.save({"format": "other"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError):
        ck.read_checkpoint(tmp_path / "bad.pt")


def test_ship_accepts_only_figures_measured_on_the_shipped_file(tmp_path):
    """The fp16 export is not the fp32 checkpoint: a card may quote only evaluations that ran the export
    (eval records the file's SHA-256; classical-only documents name no model)."""
    from model.predictor import Predictor

    torch.manual_seed(0)
    src = ck.save_checkpoint(tmp_path / "best.pt", CorrMamba(CorrMambaConfig(**TINY)).eval(),
                             version="0.0.1+step3", step=3)
    out = tmp_path / "w" / "corrmamba.pt"
    out.parent.mkdir()
    sha = ship(src, out)["sha256"]
    info = Predictor.load(out).info
    assert info.sha256 == sha == ck.file_sha256(out)
    doc = {"model": {"weights": str(out), "sha256": info.sha256}, "methods": {}}
    card = ship(src, out, {"real": doc, "real/classical": {"methods": {}}})  # the export is reproducible
    assert card["sha256"] == sha and json.loads(out.with_suffix(".json").read_text())["evaluation"]["real"]
    other = {"model": {"weights": str(src), "sha256": ck.file_sha256(src)}, "methods": {}}
    with pytest.raises(ValueError, match="'fp32'.*not on the shipped file"):
        ship(src, out, {"real": doc, "fp32": other})
    # The bytes do not depend on the file's name: a candidate exported elsewhere is promoted by a copy.
    assert ship(src, tmp_path / "candidate_step3.pt")["sha256"] == sha
    card["pose_rule"] = "vote"  # a card the service cannot serve fails at load, not at the first /pose
    out.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(ValueError, match="pose_rule 'vote'"):
        Predictor.load(out)


@pytest.mark.parametrize("weights", sorted(ck.DEFAULT_WEIGHTS.parent.rglob("*.pt")) or [ck.DEFAULT_WEIGHTS],
                         ids=lambda p: p.name)
def test_committed_checkpoints_load_and_match_their_cards(weights):
    """The shipped weights and every candidate beside them: compact, loadable, and described by a card."""
    if not weights.exists():
        pytest.skip("no shipped weights yet")
    card = json.loads(weights.with_suffix(".json").read_text())
    assert card["sha256"] == ck.file_sha256(weights)
    check_evaluation(card["evaluation"], card["sha256"])  # every figure is the committed file's own
    model, ckpt = ck.load_model(weights)
    assert ckpt["version"] == card["version"] and ckpt.get("trained") is True
    assert card["training"]["command"].startswith("corrmamba train")
    assert card["training"]["steps"] == ckpt["step"] > 0
    assert weights.stat().st_size < 20e6


def test_model_card_commands_are_complete_and_parse():
    """Every command the card records can be rerun as written: full flags, the checkpoint's step count,
    relative paths only."""
    import shlex

    from model.commands import build_parser

    card = json.loads(ck.DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    commands = [card["training"]["command"]] + [d["command"] for d in card["data"]]
    commands += [ev["command"] for ev in card["evaluation"].values()]
    for cmd in commands:
        argv = shlex.split(cmd)
        assert argv[0] == "corrmamba" and "..." not in argv, cmd
        build_parser(argv[1:]).parse_args(argv[1:])  # every flag exists (argparse exits otherwise)
        assert not any(part.startswith("/") for tok in argv for part in tok.split(",")), cmd
    train = build_parser(shlex.split(card["training"]["command"])[1:])
    planned = train.parse_args(shlex.split(card["training"]["command"])[1:]).steps
    steps = card["training"]["steps"]
    # The plan's last step, or an earlier best checkpoint that the card names.
    assert planned == steps or (planned > steps and f"step {steps}" in card["training"].get("checkpoint", ""))
    for name, ev in card["evaluation"].items():
        argv = shlex.split(ev["command"])
        assert argv[argv.index("--methods") + 1].split(",") == list(ev["methods"]), name



def test_plan_warms_up_then_ends_at_final_lr_whatever_the_length():
    from model.training import Plan

    for start, end in ((0, 10), (2000, 2600), (5, 100_000)):
        plan = Plan(start, end, 1e-3, 1e-5, warmup=min(50, (end - start) // 5))
        lrs = [plan.lr(s) for s in range(start, end)]
        assert lrs[0] < 1e-3 * 0.5 or plan.warmup == 0
        assert max(lrs) == pytest.approx(1e-3, rel=1e-3)
        assert lrs[-1] == pytest.approx(1e-5, rel=1e-9)
        decay = lrs[plan.warmup:]
        assert all(a >= b for a, b in zip(decay, decay[1:], strict=False))


def test_resume_with_a_new_budget_replans_to_the_final_lr(tiny_h5, tmp_path):
    tr.main(train_args(tiny_h5, tmp_path, 4, warmup=0, log_every=1))
    tr.main(train_args(tiny_h5, tmp_path, 8, resume=True, warmup=1, log_every=1))
    plan = ck.read_checkpoint(tmp_path / "last.pt")["plan"]
    assert plan["start"] == 4 and plan["end"] == 8 and plan["warmup"] == 1
    lrs = [float(r["lr"]) for r in csv.DictReader(open(tmp_path / "log.csv")) if r["loss"]]
    assert lrs[-1] == pytest.approx(1e-5, rel=0.5)


def adam_step_bound(t: int, beta1: float = 0.9, beta2: float = 0.999) -> float:
    """The largest |Adam update| / lr at step t over all gradient sequences (Cauchy-Schwarz on the bias-corrected
    moments; 1 at t = 1)."""
    s = sum(((1 - beta1) * beta1 ** (t - i)) ** 2 / ((1 - beta2) * beta2 ** (t - i)) for i in range(1, t + 1))
    return math.sqrt(s) * math.sqrt(1 - beta2**t) / (1 - beta1**t)


def test_resume_from_shipped_weights_warms_up_with_a_fresh_adam(tiny_h5, tmp_path):
    """--resume without last.pt starts from the shipped weights (the full network) with a fresh Adam and a
    warm-up: every weight of last.pt lies within the updates' bound of the shipped one (a fresh
    initialization would not), some moved, and Adam counted only this run's steps."""
    if not ck.DEFAULT_WEIGHTS.exists():
        pytest.skip("no shipped weights")
    shipped, ckpt0 = ck.load_model(ck.DEFAULT_WEIGHTS)
    start = int(ckpt0["step"])
    args = train_args(tiny_h5, tmp_path, start + 5, tiny=False, resume=True, lr=1e-3, warmup=3, geo_after=0,
                      side_dropout=0.0, log_every=1)
    args.init = str(ck.DEFAULT_WEIGHTS)
    tr.main(args)
    rows = [r for r in csv.DictReader(open(tmp_path / "log.csv")) if r["loss"]]
    assert [int(r["step"]) for r in rows] == [start + k for k in range(1, 6)]
    lrs = [float(r["lr"]) for r in rows]
    assert lrs[0] < lrs[1] < lrs[2] < lrs[3] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-5)
    last = ck.read_checkpoint(tmp_path / "last.pt")
    assert last["plan"]["start"] == start
    assert {float(s["step"]) for s in last["optimizer"]["state"].values()} == {5.0}
    bound = sum(lr * adam_step_bound(t) for t, lr in enumerate(lrs, start=1))
    moved = 0.0
    for name, w in shipped.state_dict().items():
        if w.is_floating_point() and name in dict(shipped.named_parameters()):
            d = float((last["state_dict"][name].float() - w).abs().max())
            assert d <= bound * 1.001 + 1e-6, (name, d, bound)
            moved = max(moved, d)
    assert moved > 0.1 * lrs[0]


def test_geometric_loss_gradient_is_finite_with_a_degenerate_essential():
    R = torch.eye(3, dtype=torch.float64)[None]
    E_gt = essential_from_pose(R, torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)).float()
    E_gt = E_gt.expand(3, 3, 3).clone()
    # set 0: NaN, set 1: all zeros (normalization would divide by 0), set 2: usable
    E = torch.randn(3, 3, 3)
    E[0], E[1] = float("nan"), 0.0
    E.requires_grad_(True)
    out = {"logits": [torch.zeros(3, 10, requires_grad=True)], "essentials": [E]}
    total, parts = corrmamba_loss(out, torch.zeros(3, 10), E_gt, None, beta=0.5)
    total.backward()
    assert torch.isfinite(total) and parts["geo"] > 0
    assert torch.isfinite(E.grad).all() and E.grad[2].abs().sum() > 0 and E.grad[:2].abs().sum() == 0


def test_train_step_skips_a_non_finite_gradient():
    from model.training import train_step

    class Poisoned(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(()))

        def forward(self, x, side, mask):
            # Finite forward, NaN gradient: sqrt at 0 (the kind of solve an SVD/eigh backward gives).
            z = torch.sqrt(self.w * 0.0) + self.w
            return {"logits": [x[..., 0] * z], "essentials": []}

    m = Poisoned()
    opt = torch.optim.Adam(m.parameters(), lr=0.1)
    batch = {"x": torch.ones(1, 4, 4), "labels": torch.ones(1, 4), "E": torch.eye(3)[None],
             "mask": torch.ones(1, 4, dtype=torch.bool)}
    _, parts = train_step(m, opt, batch, torch.zeros(1, 4, 3), 0.0, False)
    assert parts["skipped"] == 1.0 and float(m.w.detach()) == 1.0


def test_training_history_across_run_directories(tmp_path):
    """A run continued from another's weights at step s replaces that one's rows from s on; the plot takes
    the whole history."""
    from model.training import plot_log, read_logs, write_log

    head = ["step", "loss", "lr", "val_auc5", "val_auc10", "val_auc20"]

    def log(name, rows):
        p = tmp_path / name / "log.csv"
        p.parent.mkdir()
        with open(p, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(head)
            w.writerows(rows)
        return str(p)

    a = log("a", [[s, 1.0, 1e-3, "", "", ""] for s in (10, 20, 30, 40)] + [[30, "", 1e-3, 50, 60, 70]])
    b = log("b", [[s, 0.5, 1e-4, "", "", ""] for s in (30, 50)] + [[50, "", 1e-4, 55, 65, 75]])
    segs = read_logs([a, b])
    assert [f for f, _ in segs] == [a, b]
    assert [int(r["step"]) for r in segs[0][1]] == [10, 20]  # a's abandoned 30, 40 (and its val) drop out
    assert [int(r["step"]) for r in segs[1][1]] == [30, 50, 50]
    assert [f for f, _ in read_logs([b, a])] == [a]  # a later log starting earlier supersedes all of b
    png = tmp_path / "curve.png"
    plot_log([a, b], str(png), "history")
    assert png.stat().st_size > 10_000
    merged = tmp_path / "history.csv"
    write_log([r for _, rows in segs for r in rows], str(merged))
    assert [r["step"] for r in csv.DictReader(open(merged))] == ["10", "20", "30", "50", "50"]
