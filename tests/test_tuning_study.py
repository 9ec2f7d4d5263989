"""Tests of jaxtma.experiments.tuning_study: structures, held-out evaluation, the clairvoyant
bound, paired comparisons and ``jaxtma tune`` end to end (small sizes)."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, stats
from jaxtma import montecarlo as mc
from jaxtma.experiments import tuning_study
from jaxtma.filters import CTUKF, IMM, UKF, MixedIMM
from jaxtma.params import make_params

T = 48
FAMILY = families.mixed(0.5, T)


def test_structures_enumerate_the_static_choices():
    full = tuning_study.structures("ukf")
    assert UKF(min_on=2) in full and UKF(detector="bearing") in full
    assert UKF(statistic="ewma", min_on=2) in full and len(set(full)) == 6
    assert tuning_study.structures("imm") == [IMM()]
    assert len(tuning_study.structures("ukf", "quick")) == 2
    assert tuning_study.structures("ct_ukf", "quick") == [CTUKF(statistic="ewma")]
    assert CTUKF(min_on=2) in tuning_study.structures("ct_ukf")
    assert tuning_study.structures("mixed_imm", "quick") == [MixedIMM()]
    assert MixedIMM(modes=3) in tuning_study.structures("mixed_imm")
    for kind in tuning_study.KINDS:  # every kind has a salt, a cost and searchable leaves
        for f in tuning_study.structures(kind, "full"):
            assert f.kind == kind and f.search_names
        assert tuning_study.KIND_COST[kind] > 0


def test_a_turn_kind_adds_the_turn_bound_and_its_default_rows_to_the_plan():
    size = tuning_study.PROFILES["quick"]
    names = [st.name for st in tuning_study.study_plan(("ukf", "mixed_imm"), size, 600)]
    assert "turn bound" in names and "global mixed_imm" in names
    assert "turn bound" not in [st.name for st in tuning_study.study_plan(("ukf",), size, 600)]
    evaluation = [st for st in tuning_study.study_plan(("ukf", "mixed_imm"), size, 600)
                  if st.name == "held-out evaluation"][0]  # fmt: skip
    # default, no inflation, tuned ukf and mixed IMM, the mixed IMM default, the turn bound.
    k = tuning_study.KIND_COST
    want = (2 + k["ukf"] + 2 * k["mixed_imm"] + tuning_study.TURN_BOUND_COST) * 400 * 600
    assert evaluation.steps == pytest.approx(want)


@pytest.mark.slow
def test_evaluation_clairvoyant_and_gap_closed():
    base = make_params()
    imm = IMM()
    settings = {
        "default": (UKF(), base),
        "other": (UKF(), base._replace(fudge=jnp.asarray(3.0))),
        "imm": (imm, imm.default_params()),
    }
    ev = tuning_study.evaluate(jax.random.PRNGKey(2), FAMILY, settings, num_runs=8,
                               num_samples=T, progress=False)  # fmt: skip
    a = ev["default"]["all"]
    assert a["n"] == 8 and 0.0 <= a["fraction_converged"] <= 1.0
    assert ev["default"]["straight"]["n"] + ev["default"]["maneuvering"]["n"] == 8
    d = np.asarray(ev["default"]["delays"])
    assert a["mean"] == pytest.approx(d.mean())
    # The same held-out trajectories for every filter: the manoeuvre masks agree.
    assert ev["imm"]["maneuvering_mask"] == ev["default"]["maneuvering_mask"]
    c = tuning_study.compare(ev, "other", "default")
    assert c["mean_diff"] == pytest.approx(np.mean(np.asarray(ev["other"]["delays"]) - d))
    (cf, cp), cells, steps = tuning_study.clairvoyant_bound(
        jax.random.PRNGKey(2), FAMILY, num_runs=8, num_samples=T, fudges=(10.0, 1e3),
        margins=(0, 2), sigma_ws=(0.02,), progress=False,
    )  # fmt: skip
    assert cf.gate_source == "truth" and len(cells) == 4 and steps == 4 * 8 * T
    assert min(c[3] for c in cells) == pytest.approx(
        stats.member_metrics(
            mc.run(jax.random.PRNGKey(2), FAMILY, cf, cp, T, 8, progress=False), 0
        ).delays.mean
    )
    ev2 = tuning_study.evaluate(jax.random.PRNGKey(2), FAMILY,
                                {**settings, "clairvoyant": (cf, cp)}, num_runs=8,
                                num_samples=T, progress=False)  # fmt: skip
    # (At these tiny sizes the bound may be within 5 % of the defaults: no threshold here.)
    assert tuning_study.gap_closed(ev2, "clairvoyant", min_gap=0.0) == pytest.approx(1.0)
    assert tuning_study.gap_closed(ev2, "default", min_gap=0.0) == pytest.approx(0.0)
    assert tuning_study.gap_closed(ev2, "clairvoyant", min_gap=1.0) is None
    table = tuning_study.format_table(ev2)
    assert "default" in table and "imm" in table and "gap" in table
    # A standard error of 100 % and more keeps the columns aligned (shorter numbers).
    wild = copy.deepcopy(ev2)
    delays = [5.0, 2000.0] * 4
    wild["imm"]["delays"] = delays
    wild["imm"]["all"].update(mean=float(np.mean(delays)), mean_se=float(np.std(delays)))
    assert tuning_study.compare(wild, "imm", "default")["relative_se"] > 1.0
    rows = tuning_study.format_table(wild).split("\n\n")[0].splitlines()
    assert len({len(row) for row in rows}) == 1, rows


def test_budget_sizes_the_stages_to_the_budget():
    kinds = ("ukf", "imm", "ekf")

    def steps(size):
        return sum(s.steps for s in tuning_study.study_plan(kinds, size, 600))

    quick = tuning_study.PROFILES["quick"]
    for budget in (2e8, 2e9):
        size = tuning_study.budget_size(("steps", budget), kinds, 600)
        assert steps(size) <= budget and steps(size) > 0.9 * budget  # within rounding
    small = tuning_study.budget_size(("steps", 2e8), kinds, 600)
    large = tuning_study.budget_size(("steps", 2e9), kinds, 600)
    for key in ("points", "selection_runs", "eval_runs", "steps"):
        assert small[key] < large[key]
    assert small["top"] == quick["top"] and small["margins"] == quick["margins"]
    # Minutes go through the estimated seconds of the plan.
    size = tuning_study.budget_size(("minutes", 20.0), ("imm",), 600)
    secs = sum(s.seconds for s in tuning_study.study_plan(("imm",), size, 600))
    assert 0.8 * 20 * 60 < secs <= 20 * 60
    with pytest.raises(ValueError, match="smallest study"):
        tuning_study.budget_size(("minutes", 0.01), kinds, 600)


def test_stage_progress_lines_and_time_left():
    import io

    plan = [tuning_study.Stage("a", 0.0, 1.0), tuning_study.Stage("b", 0.0, 3.0)]
    out = io.StringIO()
    shown = tuning_study.StageProgress(plan, stream=out, beat=0)
    shown.start("global imm")
    shown.finish()
    shown.start("refine imm")
    shown.finish()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("[1/2] global imm: compiling...")
    left = 4 * tuning_study.COMPILE_SECONDS  # (1 + 3) compiles, no steps
    assert f"study ~{left:.0f} s left" in lines[0]
    assert lines[1].startswith("[1/2] done in") and lines[2].startswith("[2/2] refine imm")
    assert lines[-1].endswith("~0 s left")
    quiet = io.StringIO()
    tuning_study.StageProgress(plan, enabled=False, stream=quiet).start("x")
    assert quiet.getvalue() == ""


def test_duplicate_labels_and_table_width():
    ukf = UKF()
    p = ukf.default_params()
    labelled = {"default": (ukf, p), "ukf": (ukf, ukf.make_params(fudge=5.0)),
                "ukf window": (ukf, ukf.make_params(fudge=5.0)), "preset": (ukf, p),
                "other": (UKF(min_on=2), p)}  # fmt: skip
    assert tuning_study.duplicate_labels(labelled) == {"ukf window": "ukf", "preset": "default"}
    # The legend names the 'ukf window' row where there is one, and fits 100 columns.
    one = {"all": {"n": 4}}
    legend = tuning_study.legend_lines({"default": one, "ukf window": one}, {"x": "default"}, True)
    assert any("'ukf window': the best UKF with the paper's window" in ln for ln in legend)
    assert max(map(len, legend)) <= 100 and "  row 'default' is also 'x'" in " ".join(legend)
    plain = tuning_study.legend_lines({"default": one}, {}, False)
    assert not any("ukf window" in ln for ln in plain) and not any("gap" in ln for ln in plain)


# Checkpoints (issue 18): the study's units kept, a resumed study equal to an uninterrupted one.


def test_study_checkpoint_of_another_study_is_refused_naming_the_field(tmp_path):
    from jaxtma import checkpoint, tune

    fields = tuning_study.study_manifest(
        ("ukf",), family=FAMILY, family_name="mixed", profile="test",
        size=tuning_study.PROFILES["test"], seed=0, num_samples=T,
        constraints=tune.DEFAULT_CONSTRAINTS,
    )  # fmt: skip
    tuning_study.open_checkpoint(tmp_path, fields)
    # Refused as the study starts, before anything runs (no stage file appears).
    kw = dict(family=FAMILY, profile="test", num_samples=T, progress=False, checkpoint=tmp_path)
    with pytest.raises(
        checkpoint.ManifestMismatch, match=r"differs in seed: checkpoint 0, now 1 \("
    ):
        tuning_study.search_study(("ukf",), seed=1, resume=True, **kw)
    with pytest.raises(
        checkpoint.ManifestMismatch, match=r"differs in size: points: checkpoint 4, now 5 \("
    ):
        tuning_study.search_study(("ukf",), resume=True, points=5, **kw)
    with pytest.raises(checkpoint.ManifestMismatch, match=r'kinds: checkpoint \["ukf"\], now'):
        tuning_study.search_study(("ukf", "imm"), resume=True, **kw)
    with pytest.raises(ValueError, match="holds a checkpoint already; add --resume"):
        tuning_study.search_study(("ukf",), **kw)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


class _StopAt(tuning_study.StageProgress):
    """A silent display that raises KeyboardInterrupt as stage ``name`` starts (all before it
    have finished and been kept)."""

    def __init__(self, name):
        super().__init__([], enabled=False)
        self.name, self.seen = name, []

    def start(self, name):
        self.seen.append(name)
        if name == self.name:
            raise KeyboardInterrupt
        super().start(name)


def _comparable(study):
    """The study's report and tables without what depends on timing: seconds, and the
    gradient's measured cost in forward passes (the refinements' and so the rows' compute)."""
    import json

    from jaxtma import io

    rep = io.to_jsonable(study.report)
    rep.pop("seconds")
    rep.pop("compute_total")
    rep.pop("compute_trajectory_steps")
    for s in rep["searches"].values():
        s.pop("seconds")
        s["cost"].pop("refine")
    table = tuning_study.format_table(study.evaluation, None, aliases=study.aliases)
    return json.dumps(rep, sort_keys=True, allow_nan=True), table


@pytest.mark.slow
def test_interrupted_study_resumes_to_the_same_winner_tables_and_json(tmp_path):
    kw = dict(family=FAMILY, profile="test", num_samples=T, progress=False)
    ref = tuning_study.search_study(("ukf",), **kw)  # no checkpoint; compiles for the rest
    want = _comparable(ref)
    folder = tmp_path / "ck"
    # Stopped after the global stage, then after everything but the evaluation.
    for stop in ("refine ukf", "held-out evaluation"):
        shown = _StopAt(stop)
        with pytest.raises(KeyboardInterrupt):
            tuning_study.search_study(("ukf",), display=shown, checkpoint=folder,
                                      resume=stop != "refine ukf", **kw)  # fmt: skip
        assert shown.seen[-1] == stop
    kept = sorted(p.name[:-4] for p in folder.glob("*.blk"))
    assert kept == ["search-ukf-global-0", "search-ukf-global-1", "search-ukf-global-reference",
                    "search-ukf-refine-0", "search-ukf-refine-1", "search-ukf-selection",
                    "study-clairvoyant"]  # fmt: skip
    done = tuning_study.search_study(("ukf",), checkpoint=folder, resume=True, **kw)
    assert _comparable(done) == want
    assert done.winners["preset"][0] == ref.winners["preset"][0]
    for a, b in zip(done.winners["preset"][1], ref.winners["preset"][1], strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    # Corrupt two stage files: they are recomputed (never used), the rest is read.
    for name in ("search-ukf-selection", "study-evaluation"):
        path = folder / f"{name}.blk"
        raw = bytearray(path.read_bytes())
        raw[len(raw) // 2] ^= 0x10
        path.write_bytes(bytes(raw))
    opened = tuning_study.open_checkpoint(folder, _manifest(folder), resume=True)
    again = tuning_study.search_study(("ukf",), checkpoint=opened, **kw)
    assert sorted(opened.corrupt) == ["search-ukf-selection", "study-evaluation"]
    assert len(opened.restored) == 6  # every other unit read back
    assert _comparable(again) == want


def _manifest(folder):
    """The fields of the study manifest stored in ``folder``, without the checkpoint's own."""
    import json

    fields = json.loads((folder / "manifest.json").read_text())["fields"]
    return {k: v for k, v in fields.items() if k not in ("kind", "format")}


def test_every_kinds_filters_and_params_survive_a_stage_record(tmp_path):
    """What the study's units hold for every kind (filters, their differentiable and hard
    variants, params) comes back equal and of its own type; the slow test runs the UKF's."""
    from jaxtma import checkpoint

    c = checkpoint.Checkpoint(tmp_path, "tune", {})
    kinds = [s for k in tuning_study.KINDS for s in tuning_study.structures(k, "full")]
    for f in kinds:
        d = f.differentiable
        value = {"f": f, "d": d, "hard": f.with_gate("hard"), "p": f.default_params(),
                 "dp": d.default_params()}  # fmt: skip
        c.save_record("unit", value)
        back = c.load_record("unit")
        assert (back["f"], back["d"], back["hard"]) == (f, d, f.with_gate("hard"))
        for k in ("p", "dp"):
            assert type(back[k]) is type(value[k])
            for got, want in zip(back[k], value[k], strict=True):
                assert np.asarray(got).tobytes() == np.asarray(want).tobytes()


@pytest.mark.slow
def test_a_study_of_a_turn_model_reports_its_default_and_the_turn_bound():
    st = tuning_study.search_study(("ct_ukf",), family=FAMILY, profile="test", num_samples=T,
                                   progress=False)  # fmt: skip
    assert {"default", "ct default", "clairvoyant", "turn bound", "ct_ukf"} <= set(st.evaluation)
    assert st.evaluation["turn bound"]["filter"].kind == "known_turn_ukf"
    assert st.evaluation["ct default"]["filter"] == CTUKF()
    cells = st.report["turn_bound"]
    assert len(cells) == 2 * tuning_study.TURN_BOUND_CELLS
    best = min(c["mean_delay"] for c in cells)
    assert st.evaluation["turn bound"]["all"]["mean"] == pytest.approx(best, rel=1e-12)
    table = tuning_study.format_table(st.evaluation, st.compute, aliases=st.aliases)
    assert "ukf+turn" in table and "ct_ukf" in table
    assert max(len(line) for line in table.splitlines()) <= tuning_study.TABLE_WIDTH
