"""`ccmcert.certify(spec, run)`: the library's one entry from a system to a written, verified
certificate, and the `Run` value that carries the run-wide settings (issue 27)."""

from __future__ import annotations

import pytest

import ccmcert
from ccmcert.artifact import artifact
from ccmcert.artifact.artifact import load_certificate
from ccmcert.errors import CcmcertError, ConfigError
from ccmcert.train.pipeline import certify, checkpoint_path
from ccmcert.run import Run
from ccmcert.model.spec import loads_system
from ccmcert.artifact.verify import verify_certificate

# xdot = -x + u on [-1, 1] at rate 0.5: the LQR gain alone contracts on X, so the run certifies
# in its first verifier call; `rounds: 2` leaves a round to interrupt.
STABLE = """
name: stable
states: [x]
inputs: [u]
f: [-x]
g: [[1]]
equilibrium: {x: [0]}
domain: {x: [-1, 1]}
certificate: {rho: 0.5}
controller: {hidden: [4], prestabilize: lqr}
train: {rounds: 2, steps: 2, falsify: 500, linear_first: false}
"""


def test_certify_writes_the_certificate_that_verify_certifies(tmp_path):
    out = tmp_path / "stable.pt"
    done = ccmcert.certify(loads_system(STABLE), Run(time_limit=60), out)
    assert done.certified and not done.interrupted and done.grown is None
    assert out.exists() and not checkpoint_path(out).exists()
    again = verify_certificate(load_certificate(out))
    assert again.report.verdict == done.report.verdict and again.report.certified
    assert load_certificate(out).record.verdict_name == "CERTIFIED"


def test_certify_without_an_output_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    done = certify(loads_system(STABLE), Run(time_limit=60))
    assert done.certified and done.output is None and not list(tmp_path.iterdir())


def test_an_interrupted_run_leaves_the_old_file_and_a_checkpoint_that_resumes(tmp_path):
    out = tmp_path / "stable.pt"
    out.write_bytes(b"the old certificate")
    done = certify(loads_system(STABLE), Run(should_stop=lambda: True), out)
    assert done.interrupted and done.record is None and done.report is None and not done.certified
    assert out.read_bytes() == b"the old certificate"
    assert checkpoint_path(out).exists() and done.checkpoints_written == 1
    resumed = certify(loads_system(STABLE), Run(time_limit=60), out, resume=True)
    assert resumed.certified and not checkpoint_path(out).exists()
    assert verify_certificate(load_certificate(out)).report.certified


def test_resume_without_a_checkpoint_or_an_output_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="no checkpoint to resume from"):
        certify(loads_system(STABLE), Run(), tmp_path / "none.pt", resume=True)
    with pytest.raises(ConfigError, match="needs the output"):
        certify(loads_system(STABLE), Run(), None, resume=True)
    bad = tmp_path / "bad.pt"
    checkpoint_path(bad).write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="unreadable checkpoint"):
        certify(loads_system(STABLE), Run(), bad, resume=True)


def test_verification_reads_the_embedded_text_afresh(tmp_path, monkeypatch):
    """The record is verified as a reader would see it: the embedded text is parsed once more,
    never taken from the caller's object (which may have been changed since its parse)."""
    spec = loads_system(STABLE)
    parsed = []

    def counted(text, path="<string>"):
        parsed.append(path)
        return loads_system(text, path)

    monkeypatch.setattr(artifact, "loads_system", counted)
    done = certify(spec, Run(time_limit=60), tmp_path / "once.pt")
    assert done.certified and parsed == [f"{spec.path}[system_yaml]"]


@pytest.mark.parametrize("kw,match", [({"time_limit": 0}, "time limit"), ({"time_limit": float("inf")}, "time limit"),
                                      ({"time_limit": float("nan")}, "time limit"),
                                      ({"max_memory": 0}, "memory cap"), ({"max_memory": 1.5}, "memory cap")])
def test_a_run_with_impossible_settings_is_refused(kw, match):
    with pytest.raises(CcmcertError, match=match):
        Run(**kw)


def test_run_defaults():
    run = Run()
    assert run.memory == 4 << 30 and run.limit(12.0) == 12.0 and not run.should_stop()
    assert Run(time_limit=3).limit(12.0) == 3.0 and run.replace(seed=4).seed == 4


# xdot = -x + x^3 + u with LQR: contraction at rate 0.5 holds near 0 but not at x = 1 (df/dx = 2 there)
CUBIC = """
name: cubic
states: [x]
inputs: [u]
f: [-x + x**3]
g: [[1]]
equilibrium: {x: [0]}
domain: {x: [-1, 1]}
certificate: {rho: 0.5}
controller: {hidden: [4], prestabilize: lqr}
train: {rounds: 1, steps: 1, falsify: 500, linear_first: false}
"""


@pytest.mark.parametrize("how", ["replace", "in place"])
def test_a_spec_changed_after_its_parse_is_verified_from_its_text(tmp_path, how):
    """A spec whose domain was shrunk after its parse (by dataclasses.replace or in place) trains
    on the small box, but the file embeds the text, on whose X the loop does not contract: the
    verdict written is verify's on that text, not CERTIFIED."""
    import dataclasses

    import numpy as np

    spec = loads_system(CUBIC)
    if how == "replace":
        small = dataclasses.replace(spec, domain=np.array([[-0.5, 0.5]]))
    else:
        small = spec
        small.domain[0] = [-0.5, 0.5]
    done = certify(small, Run(time_limit=60), tmp_path / "cubic.pt")
    again = verify_certificate(load_certificate(tmp_path / "cubic.pt"))
    assert not done.certified and not again.report.certified
    assert load_certificate(tmp_path / "cubic.pt").record.verdict_name == str(again.report.verdict)
