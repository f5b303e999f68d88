"""The packaged configs' ``# defaults: key: value`` comments state the runner's real defaults."""

import dataclasses
import importlib
import re

import pytest
import yaml

from torchprim_experiments import configs_dir, registry

_DEFAULT = re.compile(r"^# defaults: (\w+): ([^#]+?)\s*(#.*)?$")


def _documented_defaults():
    out = []
    for path in sorted(configs_dir().glob("*.yaml")):
        for line in path.read_text(encoding="utf-8").splitlines():
            m = _DEFAULT.match(line)
            if m:
                out.append((path, m.group(1), yaml.safe_load(m.group(2))))
    return out


DOCUMENTED = _documented_defaults()


def test_some_configs_document_their_defaults():
    assert len(DOCUMENTED) >= 15  # the reproductions' sensing / noise / protocol switches


@pytest.mark.parametrize("path,key,value", DOCUMENTED, ids=[f"{p.stem}:{k}" for p, k, _ in DOCUMENTED])
def test_a_documented_default_is_the_runner_default_and_not_overridden(path, key, value):
    cfg = yaml.safe_load(path.read_text(encoding="utf-8"))
    assert key not in cfg, f"{path.name} sets {key} in its body: the '# defaults:' comment would mislead"
    module = importlib.import_module(registry()[cfg["experiment"]])
    fields = {f.name: f for f in dataclasses.fields(module.Config)}
    assert key in fields, f"{path.name}: {key} is not a field of {module.__name__}.Config"
    assert fields[key].default == value, f"{path.name}: documents {key}: {value!r}, the runner's default is {fields[key].default!r}"
