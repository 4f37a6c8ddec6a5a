"""bench/installations.py's variants are correct installations of the shipped config: each
changes what it names, the simulator is fitted the same (no true mounts apart), and the
config's own rules accept it."""

from __future__ import annotations

from bench.installations import VARIANTS, variant_config
from symeterd.config import load_config
from tests.conftest import ROOT


def test_every_variant_is_a_valid_correct_installation():
    shipped = load_config(ROOT / "config.toml")
    for name, changes in VARIANTS.items():
        cfg = variant_config(shipped, changes)
        for section, kv in changes.items():
            part = cfg
            for attr in section.split("."):
                part = getattr(part, attr)
            for key, value in kv.items():
                assert getattr(part, key) == value, (name, section, key)
        assert not cfg.sim.true_mounts.given, name  # the simulator is given what the config says
    assert variant_config(shipped, {}) == shipped
