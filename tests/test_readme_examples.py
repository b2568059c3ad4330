"""The README's Python examples run as written, and the public API they use exists."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import cmlkernel
from cmlkernel.feature import _REGISTRY, feature_types

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_public_api_names_resolve() -> None:
    assert cmlkernel.__version__
    assert cmlkernel.__doc__
    assert set(cmlkernel.__all__) == {"__version__", *cmlkernel._EXPORTS}
    for name in cmlkernel.__all__:
        assert getattr(cmlkernel, name) is not None, name
    with pytest.raises(AttributeError):
        cmlkernel.no_such_name  # noqa: B018
    import sensors.sim

    assert set(sensors.sim.__all__) == set(sensors.sim._EXPORTS)
    for name in sensors.sim.__all__:
        assert getattr(sensors.sim, name) is not None, name


@pytest.mark.parametrize("index", range(len(_python_blocks())))
def test_readme_block_runs(index: int) -> None:
    code = _python_blocks()[index]
    assert "from cmlkernel import" in code  # the examples use the public API
    before = set(_REGISTRY)
    try:
        exec(compile(code, f"README.md[python block {index}]", "exec"), {"__name__": "readme"})
    finally:
        for name in set(_REGISTRY) - before:  # a type the example registered
            _REGISTRY.pop(name)


def test_readme_feature_type_jacobians_match_finite_differences() -> None:
    """The example's Jacobians are right (checked here, not trusted from the example)."""
    code = next(b for b in _python_blocks() if "class Beacon" in b).split("rng = ")[0]
    ns: dict[str, object] = {"__name__": "readme"}
    before = set(_REGISTRY)
    try:
        exec(compile(code, "README.md[feature type]", "exec"), ns)
        ft = feature_types()["beacon"]()
        rng = np.random.default_rng(3)
        for _ in range(5):
            sp, x = rng.uniform(-3, 3, 3), rng.uniform(-5, 5, 2)
            pred = ft.measure(sp, x, "beacon_offset")
            eps = 1e-6
            Hp = np.stack([(ft.measure(sp + eps * e, x, "beacon_offset").z - pred.z) / eps
                           for e in np.eye(3)], -1)
            Hf = np.stack([(ft.measure(sp, x + eps * e, "beacon_offset").z - pred.z) / eps
                           for e in np.eye(2)], -1)
            np.testing.assert_allclose(pred.H_pose, Hp, atol=1e-5)
            np.testing.assert_allclose(pred.H_feature, Hf, atol=1e-5)
    finally:
        for name in set(_REGISTRY) - before:
            _REGISTRY.pop(name)


def test_cli_reference_matches_the_parser() -> None:
    from cmlkernel.cli_reference import END, START, render, splice

    text = README.read_text(encoding="utf-8")
    assert START in text and END in text
    assert splice(text, render()) == text, (
        "README's CLI reference is stale: python -m cmlkernel.cli_reference --write README.md")
