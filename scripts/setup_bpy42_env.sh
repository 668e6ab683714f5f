#!/usr/bin/env bash
# Creates .venv-bpy42 at the repository root: the second test environment, where the rig tests run
# under Blender 4.2 LTS (bpy 4.2.0 cannot share .venv with bpy 5.0.1). It holds only what those tests
# import: numpy and scipy at the project's pins, bpy from the `blender42` extra, pytest and hypothesis
# from the `test` extra; the project itself is not installed (pytest finds it from the repository root).
# Idempotent: a stamp holding the hash of that pin list makes a second run a no-op.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv-bpy42"
stamp="$venv/.lamp-installed"

# pyproject.toml stays the one place for versions: the pins are read from it, never repeated here.
pins="$(python3 - "$root/pyproject.toml" <<'PY'
import sys, tomllib

project = tomllib.load(open(sys.argv[1], "rb"))["project"]
extras = project["optional-dependencies"]
wanted = {"numpy": project["dependencies"], "scipy": project["dependencies"],
          "pytest": extras["test"], "hypothesis": extras["test"]}
for name, deps in wanted.items():
    pin = next((d for d in deps if d.replace(" ", "").startswith(name + "==")), None)
    if pin is None:
        sys.exit(f"pyproject.toml: no exact pin for {name}, which .venv-bpy42 needs")
    print(pin.replace(" ", ""))
for dep in extras["blender42"]:
    print(dep.replace(" ", ""))
PY
)"
want="$(printf '%s\n' "$pins" | sha256sum | cut -d' ' -f1)"

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$venv/bin/python" -c "import numpy, scipy, pytest" 2>/dev/null; then
    exit 0
fi

echo "[setup] preparing $venv for the bpy 4.2 rig tests (first run only; a few minutes)" >&2
if [ ! -x "$venv/bin/python" ]; then
    python3.11 -m venv "$venv" 2>/dev/null || python3 -m venv "$venv"
fi
py="$venv/bin/python"
"$py" -m pip install --quiet --upgrade pip
mapfile -t pin_list <<<"$pins"
# The pins double as constraints so that bpy's own requirements cannot move numpy off its pin.
constraints="$(mktemp)"
trap 'rm -f "$constraints"' EXIT
printf '%s\n' "$pins" > "$constraints"
"$py" -m pip install --quiet -c "$constraints" "${pin_list[@]}"

echo "$want" > "$stamp"
echo "[setup] $venv done" >&2
