"""certificate.region: grow (issue 13): the largest certified sub-box x* + s (X - x*), recorded as
domain_scale and rebuilt by verify from the embedded system file."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from ccmcert.artifact.artifact import load_certificate, read_record, save
from ccmcert.cli.cli import app
from ccmcert.errors import ArtifactError, ConfigError
from ccmcert.model.spec import loads_system, scaled_domain
from ccmcert.artifact.verify import verify_certificate
from ccmcert.run import Run

# xdot = x^3 + u with the LQR gain K = 2 and (almost) no training: contraction at rate 0.5 holds
# exactly where 3 x^2 - 2 + 0.5 < 0, |x| < 0.707, so the growth must stop at x in [-0.5, 0.5].
CUBIC = """
name: cubic
states: [x]
inputs: [u]
f: [x**3]
g: [[1]]
equilibrium: {x: [0]}
domain: {x: [-2, 2]}
certificate: {rho: 0.5, region: grow}
controller: {hidden: [4], prestabilize: lqr}
train: {rounds: 1, steps: 1, falsify: 1000}
"""


@pytest.fixture(scope="module")
def cubic(tmp_path_factory):
    d = tmp_path_factory.mktemp("grow")
    system, out = d / "cubic.yaml", d / "cubic.pt"
    system.write_text(CUBIC)
    r = CliRunner().invoke(app, ["train", str(system), "-o", str(out)])
    assert r.exit_code == 0, r.output[-3000:]
    assert "0.375: FALSIFIED" in " ".join(r.output.split())
    return out


def test_grown_certificate_is_the_last_certified_scale(cubic):
    cert = load_certificate(cubic)
    assert cert.record.domain_scale == 0.25
    assert cert.domain.tolist() == [[-0.5, 0.5]]
    res = verify_certificate(cert)
    assert res.report.certified, res.report.reason
    assert "x* + 0.25 (X - x*)" in res.checks[0].detail


def test_an_enlarged_scale_is_not_certified(cubic, tmp_path):
    rec = read_record(cubic)
    out = tmp_path / "enlarged.pt"
    save(rec.replace(domain_scale=0.5), out)
    assert not verify_certificate(load_certificate(out)).report.certified


@pytest.mark.parametrize("bad", [0.0, -0.25, 1.5, float("nan")])
def test_an_impossible_scale_is_refused(cubic, tmp_path, bad):
    out = tmp_path / "bad.pt"
    save(read_record(cubic).replace(domain_scale=bad), out)
    with pytest.raises(ArtifactError, match="domain_scale"):
        load_certificate(out)


@pytest.mark.parametrize("s", [0.125, 0.3, 0.999, 1.0])
def test_scaled_domain_lies_in_the_domain_and_holds_x_star(s):
    X = np.array([[-1.3, 2.7], [0.1, 0.9], [-5.0, -1.0]])
    xs = np.array([0.2, 0.35, -4.9])
    D = scaled_domain(X, xs, s)
    assert (D[:, 0] >= X[:, 0]).all() and (D[:, 1] <= X[:, 1]).all()
    assert (D[:, 0] <= xs).all() and (xs <= D[:, 1]).all()
    if s == 1.0:
        assert (D == X).all()
    assert np.allclose(D - xs[:, None], s * (X - xs[:, None]))


def test_region_key_is_checked():
    with pytest.raises(Exception, match="certificate.region"):
        loads_system(CUBIC.replace("region: grow", "region: biggest"))


def test_a_scale_without_region_grow_is_refused(cubic, tmp_path):
    """domain_scale belongs to certificate.region grow: in a file whose embedded system says
    exact, it is refused (the claim would silently be on a sub-box)."""
    rec = read_record(cubic)
    out = tmp_path / "exact.pt"
    save(rec.replace(system_yaml=rec.system_yaml.replace("region: grow", "region: exact")), out)
    with pytest.raises(ArtifactError, match="domain_scale"):
        load_certificate(out)


def test_the_verdict_names_the_sub_box(cubic):
    res = verify_certificate(load_certificate(cubic))
    assert "sub-box x* + 0.25 (X - x*) = [[-0.5, 0.5]]" in res.report.reason


def test_every_scale_starts_from_the_linear_designs_for_its_sub_box():
    """A scale whose linear part alone is certified needs no training (0 rounds): each scale starts
    fresh with the designs for its own sub-box, not from the last scale's trained weights."""
    from ccmcert.train.grow import grow

    grown = grow(loads_system(CUBIC), Run(time_limit=60))
    steps = grown.steps
    assert grown.scale == 0.25 and [st["scale"] for st in steps] == [0.125, 0.25, 0.375]
    assert [st["rounds"] for st in steps[:2]] == [0, 0] and steps[2]["verdict"] != "CERTIFIED"


# ---------------------------------------------------------------- interrupted and resumed (issue 26)

TRAINED = CUBIC.replace("train: {rounds: 1, steps: 1, falsify: 1000}",
                        "train: {rounds: 1, steps: 1, falsify: 1000, linear_first: false}")  # every scale trains


class StopAtScale:
    """The progress of a grown run and its should_stop: true once training at `scale` has begun."""

    def __init__(self, scale: float):
        self.scale, self.now = scale, ""

    def start(self, total=None, description: str = "") -> None:
        self.now = description

    def update(self, completed=None, **fields) -> None:
        pass

    def stop(self) -> None:
        pass

    def __call__(self) -> bool:
        return f"at scale {self.scale:g}" in self.now


@pytest.mark.parametrize("at", [0.125, 0.375])  # the first scale, and a later one that fails
def test_a_grown_run_interrupted_at_any_scale_resumes_to_the_same_verdict(at):
    from ccmcert.train.grow import grow

    spec = loads_system(TRAINED)
    whole = grow(spec, Run(time_limit=120))
    assert whole.scale == 0.25 and [st["verdict"] for st in whole.steps] == ["CERTIFIED", "CERTIFIED", "FALSIFIED"]
    saved, stop = [], StopAtScale(at)
    cut = grow(spec, Run(time_limit=120, progress=stop, should_stop=stop), checkpoint=saved.append)
    assert cut.interrupted and cut.at == at and saved and saved[-1]["grow"]["index"] == [0.125, 0.25, 0.375].index(at)
    assert [st["scale"] for st in saved[-1]["grow"]["steps"]] == [s for s in (0.125, 0.25) if s < at]
    resumed = grow(spec, Run(time_limit=120), resume=saved[-1])
    assert resumed.scale == whole.scale and not resumed.interrupted
    assert [(st["scale"], st["verdict"]) for st in resumed.steps] == [(st["scale"], st["verdict"]) for st in whole.steps]
    rec, final = resumed.certificate()
    assert final.report.certified and rec.domain_scale == 0.25, final.report.reason
    # interrupted at 0.375, the certified 0.25 comes from the checkpoint's record, verified afresh
    assert (resumed.result is None) == (at == 0.375)


def test_the_cli_resumes_a_grown_run_and_reports_the_whole_run(tmp_path):
    from ccmcert.artifact.artifact import save as save_checkpoint
    from ccmcert.train.grow import grow

    system, out = tmp_path / "cubic.yaml", tmp_path / "cubic.pt"
    system.write_text(TRAINED)
    spec = loads_system(TRAINED, str(system))
    saved, stop = [], StopAtScale(0.375)
    grow(spec, Run(progress=stop, should_stop=stop), checkpoint=saved.append)
    save_checkpoint({**saved[-1], "system_yaml": spec.source}, tmp_path / "cubic.ckpt.pt")  # as `train` writes it
    r = CliRunner().invoke(app, ["train", str(system), "-o", str(out), "--resume"])
    assert r.exit_code == 0, r.output[-3000:]
    text = " ".join(r.output.split())
    assert "grown in" in text and "over 3 scales" in text and "0.375: FALSIFIED" in text, text[-2000:]
    assert "the certified sub-box of X: x in [-0.5, 0.5]" in text
    assert load_certificate(out).record.domain_scale == 0.25 and not (tmp_path / "cubic.ckpt.pt").exists()


def test_a_grown_runs_progress_lines_name_the_scale(tmp_path):
    system = tmp_path / "cubic.yaml"
    system.write_text(TRAINED)
    r = CliRunner().invoke(app, ["train", str(system), "-o", str(tmp_path / "c.pt")])
    assert r.exit_code == 0, r.output[-3000:]
    for s in ("0.125", "0.25", "0.375"):
        assert f"training at scale {s} round 1" in r.output, r.output[-3000:]


def test_a_checkpoint_of_another_file_or_a_malformed_one_is_refused():
    from ccmcert.errors import ConfigError
    from ccmcert.train.grow import grow

    spec = loads_system(TRAINED)
    saved, stop = [], StopAtScale(0.375)
    grow(spec, Run(progress=stop, should_stop=stop), checkpoint=saved.append)
    state = {k: v for k, v in saved[-1].items() if k not in ("controller", "metric", "optimizer", "round", "elapsed")}
    with pytest.raises(ConfigError, match="another version"):
        grow(spec, resume={**state, "system_yaml": spec.source + "# edited\n"})
    with pytest.raises(ConfigError, match="malformed"):
        grow(spec, resume={**state, "grow": {**state["grow"], "index": 99}})
    with pytest.raises(ConfigError, match="malformed"):
        grow(spec, resume={**state, "grow": {"index": 0}})


def test_a_checkpoints_record_is_written_with_the_verdict_of_its_re_verification():
    """The record of the last certified scale comes back from the checkpoint (a file): the
    certificate written from it states what verify finds now, not what the checkpoint says."""
    from ccmcert.train.grow import grow

    spec = loads_system(TRAINED)
    saved, stop = [], StopAtScale(0.375)
    grow(spec, Run(progress=stop, should_stop=stop), checkpoint=saved.append)
    state = saved[-1]
    rec = state["grow"]["record"]
    assert rec is not None and rec["verdict"]["verdict"] == "CERTIFIED"
    bad = {**rec, "roa": {**rec["roa"], "ball_radius": rec["roa"]["ball_radius"] * 4}}  # a region it does not prove
    resumed = grow(spec, Run(should_stop=lambda: True), resume={**state, "grow": {**state["grow"], "record": bad}})
    written, final = resumed.certificate()
    assert not final.report.certified and written.verdict["verdict"] == str(final.report.verdict) != "CERTIFIED"
    assert written.roa is None
    with pytest.raises(ConfigError, match="another version"):
        grow(spec, resume={k: v for k, v in state.items() if k != "system_yaml"})  # a checkpoint naming no file
