"""Pose priors: the uniform box reproduces SCOPE exactly, the learned MDN samples, scores,
trains (both objectives), checkpoints and evaluates; bad inputs give clear errors."""

import math

import pytest
import torch
from helpers import SMALL_SCOPE, TINY_MDN

from scope_torch import sim
from scope_torch.events import ContactEvent
from scope_torch.priors import (
    MDNConfig,
    MDNPrior,
    PriorDataset,
    UniformBoxPrior,
    context_features,
    grasp_valid_xzt,
    load_prior,
    save_prior,
    train_prior,
)
from scope_torch.scope import Scope, ScopeConfig

D = torch.float64


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("prior") / "train.npz"
    return PriorDataset.from_events(sim.sample_dual_arm_events(6, seed=0), path=path)


@pytest.fixture(scope="module")
def trained(dataset):
    model = MDNPrior(TINY_MDN, seed=0)
    hist = train_prior(model, dataset, epochs=25, lr=1e-2, batch_size=3, seed=0)
    return model, hist


def test_uniform_box_prior_reproduces_the_base_estimator_exactly(dataset):
    ev = dataset.events[:3]
    cfg = ScopeConfig(**SMALL_SCOPE)
    a = Scope(cfg).run_batch(ev, seed=5)
    b = Scope(cfg, prior=UniformBoxPrior.from_config(cfg)).run_batch(ev, seed=5)
    for k in ("poker", "tool"):
        assert torch.equal(a.poses[k].xzt, b.poses[k].xzt)
        assert torch.equal(a.poses[k].log_weights, b.poses[k].log_weights)
        assert torch.equal(a.particles[k], b.particles[k])
    for ha, hb in zip(a.history, b.history, strict=True):
        for key in ha:
            assert torch.equal(ha[key], hb[key]), key
    # a single (unbatched) event too
    one = dataset.events[1]
    a1 = Scope(cfg).run(one, seed=2)
    b1 = Scope(cfg, prior=UniformBoxPrior.from_config(cfg)).run(one, seed=2)
    assert torch.equal(a1.poses["tool"].xzt, b1.poses["tool"].xzt)


def test_uniform_log_prob(dataset):
    ev = dataset.events[:2]
    prior = UniformBoxPrior()
    ctx = {"event": ev, "object": "tool"}
    x = prior.sample(7, ctx, torch.Generator().manual_seed(0))
    assert x.shape == (2, 7, 3)
    lp = prior.log_prob(x, ctx)
    vol = math.prod(2 * h for h in prior.init_box["tool"])
    assert torch.allclose(lp, torch.full_like(lp, -math.log(vol)))
    out = x.clone()
    out[:, 0, 0] = 0.5  # far outside the box
    assert torch.isneginf(prior.log_prob(out, ctx)[:, 0]).all()


def test_features_never_read_the_truth(dataset):
    ev = dataset.events[:2]
    blind = ContactEvent(ev.poker, ev.tool, None, ev.info)
    for k in ("poker", "tool"):
        f = context_features(ev, k, TINY_MDN.object_names)
        assert f.shape == (2, TINY_MDN.n_features)
        assert torch.equal(f, context_features(blind, k, TINY_MDN.object_names))
        assert torch.isfinite(f).all()


def test_training_lowers_the_nll_and_samples_are_valid(dataset, trained):
    model, hist = trained
    assert hist["train_loss"][-1] < hist["train_loss"][0] - 1.0
    assert len(hist["step_loss"]) == hist["steps"] == 25 * 2
    ev = dataset.events[:3]
    for k in ("poker", "tool"):
        ctx = {"event": ev, "object": k}
        x = model.sample(5, ctx, torch.Generator().manual_seed(1))
        assert x.shape == (3, 5, 3) and x.dtype == D
        half = torch.tensor(model.config.init_box[k], dtype=D)
        assert bool((x.abs() <= half).all())
        assert bool(grasp_valid_xzt(getattr(ev, k), x, model.config.grasp_tol).all())
        lp = model.log_prob(x, ctx)
        assert lp.shape == (3, 5) and torch.isfinite(lp).all()
    # unbatched event
    x1 = model.sample(4, {"event": dataset.events[0], "object": "tool"}, torch.Generator())
    assert x1.shape == (4, 3)
    # the learned prior drives SCOPE, with and without its log-prior term in the score
    for eta in (0.0, 0.1):
        res = Scope(ScopeConfig(eta_prior=eta, **SMALL_SCOPE), prior=model).run_batch(ev, seed=0)
        assert res.estimate()["tool"].shape == (3, 4, 4)


def test_log_prob_gradient_matches_finite_differences(dataset, trained):
    model = MDNPrior(TINY_MDN, seed=3)
    model.load_state_dict(trained[0].state_dict())
    model.to(D)
    ev = dataset.events[:2]
    ctx = {"event": ev, "object": "tool"}
    x = model.sample(3, ctx, torch.Generator().manual_seed(2)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: model.log_prob(v, ctx), (x,), eps=1e-7, atol=1e-5)


def test_checkpoint_round_trip(tmp_path, dataset, trained):
    model, _ = trained
    path = tmp_path / "p.pt"
    save_prior(model, path, extra={"streams": dataset.streams})
    again = load_prior(path)
    assert again.config == model.config
    assert again.extra["streams"] == [list(s) for s in dataset.streams]
    ctx = {"event": dataset.events[:2], "object": "tool"}
    a = model.sample(6, ctx, torch.Generator().manual_seed(4))
    b = again.sample(6, ctx, torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    assert torch.equal(model.log_prob(a, ctx), again.log_prob(a, ctx))


def test_dataset_round_trip_and_callbacks_and_checkpoints(tmp_path, dataset):
    path = tmp_path / "d.npz"
    dataset.save(path)
    back = PriorDataset.load(path)
    assert len(back) == len(dataset) and back.streams == dataset.streams
    for k in ("poker", "tool"):
        assert torch.allclose(back.targets(k), dataset.targets(k))
        assert torch.allclose(
            back.features(k, TINY_MDN.object_names), dataset.features(k, TINY_MDN.object_names)
        )
    seen = []
    ck = tmp_path / "ck.pt"
    model = MDNPrior(TINY_MDN, seed=1)
    hist = train_prior(
        model,
        dataset,
        epochs=2,
        batch_size=4,
        callbacks=[seen.append],
        checkpoint_path=ck,
        val_dataset=back,
    )
    kinds = [d["kind"] for d in seen]
    assert kinds.count("epoch") == 2 and kinds.count("step") == 4
    assert all({"step", "epoch", "loss"} <= set(d) for d in seen)
    assert ck.exists() and load_prior(ck).extra["epoch"] == hist["best_epoch"]
    # seeding: the same seed trains to the same weights
    m2 = MDNPrior(TINY_MDN, seed=1)
    train_prior(m2, dataset, epochs=2, batch_size=4, val_dataset=back)
    for (n1, p1), (_, p2) in zip(model.state_dict().items(), m2.state_dict().items(), strict=True):
        assert torch.equal(p1, p2), n1


def test_self_supervised_objective_lowers_its_loss(dataset):
    """Trained without the truth, from SCOPE's smooth losses; the expected objective (same
    draws before and after) goes down."""
    from scope_torch.priors import SelfSupervisedConfig, self_supervised_loss

    blind = PriorDataset(ContactEvent(dataset.events.poker, dataset.events.tool, None, {}))
    model = MDNPrior(TINY_MDN, seed=0)
    ss = SelfSupervisedConfig(n_contacts=8, penetration_points=32)
    cfg = ScopeConfig()
    idx = torch.arange(len(blind))

    def loss():
        with torch.no_grad():
            g = torch.Generator().manual_seed(123)
            return float(self_supervised_loss(model, blind, idx, g, ss, cfg))

    model.fit_normaliser(
        torch.cat([blind.features(k, TINY_MDN.object_names) for k in ("poker", "tool")])
    )
    before = loss()
    hist = train_prior(
        model,
        blind,
        epochs=6,
        lr=1e-2,
        batch_size=6,
        objective="self_supervised",
        self_supervised=ss,
    )
    assert len(hist["step_loss"]) == 6
    assert loss() < before


def test_bad_inputs(tmp_path, dataset, trained):
    model, _ = trained
    ev = dataset.events[:2]
    with pytest.raises(ValueError, match="objective"):
        train_prior(model, dataset, epochs=1, objective="magic")
    with pytest.raises(TypeError, match="context"):
        model.sample(3, ev, torch.Generator())
    with pytest.raises(ValueError, match="object"):
        model.sample(3, {"event": ev, "object": "hammer"}, torch.Generator())
    with pytest.raises(ValueError, match="n must be"):
        UniformBoxPrior().sample(0, {"event": ev, "object": "tool"}, torch.Generator())
    ctx = {"event": ev, "object": "tool"}
    with pytest.raises(ValueError, match="shape"):
        model.log_prob(torch.zeros(5, 3, dtype=D), ctx)
    bad = torch.zeros(2, 4, 3, dtype=D)
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model.log_prob(bad, ctx)
    with pytest.raises(ValueError, match="NaN"):
        UniformBoxPrior().log_prob(bad, ctx)
    blind = PriorDataset(ContactEvent(ev.poker, ev.tool, None, {}))
    with pytest.raises(ValueError, match="truth"):
        train_prior(model, blind, epochs=1)
    with pytest.raises(ValueError, match="epochs"):
        train_prior(model, dataset, epochs=0)
    with pytest.raises(ValueError, match="init_box"):
        UniformBoxPrior(init_box={"poker": (0.01, 0.01)})
    with pytest.raises(ValueError, match="uniform_mix"):
        MDNConfig(uniform_mix=1.0)
    junk = tmp_path / "junk.pt"
    torch.save({"hello": 1}, junk)
    with pytest.raises(ValueError, match="not a scope_torch prior"):
        load_prior(junk)
    with pytest.raises(FileNotFoundError):
        load_prior(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="features"):
        model.mixture(torch.zeros(3, 5))
    # not a batched event: refused before anything is written
    for not_a_batch in (ev[0], "events.npz"):
        with pytest.raises(TypeError, match="batched ContactEvent"):
            PriorDataset.from_events(not_a_batch, path=tmp_path / "nothing" / "x.npz")
    assert not (tmp_path / "nothing").exists()


def test_scope_always_holds_a_prior_and_the_box_prior_follows_the_event_device():
    """One path for the initial particles: without a prior Scope holds the paper's box
    (UniformBoxPrior from its config); the box prior draws on the event's device with a
    generator of that device (a CPU generator on CPU here; the CUDA module repeats it)."""
    from scope_torch import sim
    from scope_torch.pose_prior import UniformBoxPrior as Box

    sc = Scope(ScopeConfig(**SMALL_SCOPE))
    assert isinstance(sc.init_prior, Box) and sc.prior is None
    assert sc.init_prior.init_box == {k: tuple(v) for k, v in sc.config.init_box.items()}
    ev = sim.sample_dual_arm_event(seed=2)
    x = sc.init_prior.sample(7, {"event": ev, "object": "tool"}, torch.Generator().manual_seed(0))
    assert x.shape == (7, 3) and x.device == ev.tool.wrench.device
    with pytest.raises(TypeError, match="prior must be a PosePrior"):
        Scope(ScopeConfig(), prior=object())
