"""The fuzz suite (``tests/fuzz.py``): mutated run files, DICOM series, landmark files, images and
meshes never crash headmodel, never end in an internal error or a traceback, never leave a partial
output, never touch an input.

CI runs a fixed, seeded sample of each kind (the counts below keep the suite's time: about two
minutes on one worker); ``python -m tests.fuzz --cases 200`` runs a campaign
(``docs/reliability.md`` has the last one's table).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fuzz import campaign, table

pytestmark = pytest.mark.xdist_group("fuzz")

#: kind -> (cases, every how many one also runs end to end); a mesh case reads and places the scan (~4 s)
CI_CASES = {"yaml": (60, 15), "dicom": (24, 8), "landmarks": (36, 12), "image": (30, 10), "mesh": (8, 0)}
#: the seed of the CI sample (a campaign varies it)
CI_SEED = 20261222


@pytest.mark.parametrize("kind", list(CI_CASES))
def test_mutated_inputs_end_in_a_model_or_a_clear_error(kind: str, fuzz_root: Path) -> None:
    n, run_every = CI_CASES[kind]
    outcomes = campaign([kind], n, CI_SEED, fuzz_root, run_every)
    assert len(outcomes) == n
    findings = [f"{o.case.name} ({o.case.action}: {o.case.op}): {'; '.join(o.findings)} [{o.lead[:200]}]"
                for o in outcomes if o.findings]  # fmt: skip
    assert not findings, table(outcomes) + "\n" + "\n".join(findings)
    # the sample exercises both outcomes: mutants that still build a model, and mutants refused clearly
    codes = {o.code for o in outcomes}
    assert 0 in codes and codes & {2, 3, 4}, table(outcomes)
    if run_every:
        assert any(o.case.action == "run" for o in outcomes)
