"""One tiny-preset generation per test session, shared by the sim tests."""
import os

import pytest

TINY_SEED = 3


@pytest.fixture(scope="session")
def tiny_sim(tmp_path_factory):
    from proteus_edge.sim import generate

    os.environ.setdefault("PROTEUS_NO_PROGRESS", "1")
    out = tmp_path_factory.mktemp("sim") / "tiny"
    report = generate.main("tiny", TINY_SEED, out, workers=2, show_progress=False)
    return out, report
