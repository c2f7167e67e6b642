"""The declared dependency bounds cover the library APIs the code calls."""

import inspect
import re
from importlib.metadata import requires, version

import pytest

# (package, the oldest version with the API, the callable, a parameter the code passes)
APIS = [("scipy", "1.15", "scipy.stats:bootstrap", "rng")]


def _lower_bound(package: str) -> tuple[int, ...]:
    for req in requires("ninjadesc") or []:
        m = re.match(rf"{package}\s*>=\s*([0-9.]+)", req)
        if m and "extra ==" not in req:
            return tuple(int(x) for x in m.group(1).split("."))
    raise AssertionError(f"ninjadesc declares no lower bound for {package}")


@pytest.mark.parametrize("package, since, target, param", APIS)
def test_lower_bounds_allow_no_version_without_the_api_we_call(package, since, target, param):
    import importlib

    assert _lower_bound(package) >= tuple(int(x) for x in since.split(".")), \
        f"{package}>={'.'.join(map(str, _lower_bound(package)))} allows versions without {target}({param}=…)"
    mod, name = target.split(":")
    fn = getattr(importlib.import_module(mod), name)
    assert param in inspect.signature(fn).parameters, f"{package} {version(package)}: {target} has no {param}"
