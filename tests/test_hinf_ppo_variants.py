"""hinf_ppo_aliengo.py end to end in the paper's other training settings (the "ours" variant,
resume and determinism: test_hinf_ppo.py; a file of its own so that the two share the
suite's two processes)."""

import pytest

import hinf_ppo_aliengo as hp
from tests import golden
from tests.test_hinf_ppo import VARIANT_FLAGS, check_variant_run, tiny, workdir  # noqa: F401


@pytest.mark.parametrize("name", [name for name in VARIANT_FLAGS if name != "ours"])
def test_each_variant_trains_and_checkpoints(workdir, name):  # noqa: F811
    hp.main(tiny(name, **VARIANT_FLAGS[name]))
    check_variant_run(name)
    if name == "ours-on-the-map":  # as when recorded (tests/golden.py): refactors keep the numbers
        golden.assert_matches("aliengo_ours_map", golden.read_log(name))
