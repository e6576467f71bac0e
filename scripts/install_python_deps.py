"""Installs export/requirements.txt into the virtual environment that runs this script, keeping
the disk's peak use low: torch's Linux wheels from PyPI bring the CUDA libraries (≈ 5 GB
installed), and a plain `pip install -r` downloads every wheel before it installs any, so its peak
was 8.85 GB (measured), more than some CI machines have free.

- torch and torchvision are installed without their dependencies, then each of those
  dependencies by itself, so that only one group of wheels waits on the disk at a time;
- triton is left out: it is the compiler behind `torch.compile` (1 GB installed), which nothing in
  this project calls, and `import torch` does not need it;
- the rest of the requirements file is then installed as usual.

Usage: .venv/bin/python scripts/install_python_deps.py export/requirements.txt
"""

import importlib.metadata
import re
import subprocess
import sys

# packages whose own requirements we install one by one
WITHOUT_DEPS = ("torch", "torchvision")
# requirements of those never installed (see above); torch itself is torchvision's
SKIPPED = {"triton", "torch"}


def name_of(requirement: str) -> str:
    return re.split(r"[\s;<>=~!\[]", requirement.strip(), maxsplit=1)[0].lower()


def pip(*args: str) -> None:
    # --no-warn-conflicts: pip would otherwise report the missing triton after every step
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "install",
        "--quiet",
        "--disable-pip-version-check",
        "--no-warn-conflicts",
        *args,
    ]
    subprocess.run(cmd, check=True)


def main(requirements_file: str) -> None:
    with open(requirements_file) as f:
        lines = [l.split("#", 1)[0].strip() for l in f]
    lines = [l for l in lines if l]
    # in the order WITHOUT_DEPS gives (torchvision after the torch it needs)
    heavy = sorted(
        (l for l in lines if name_of(l) in WITHOUT_DEPS), key=lambda l: WITHOUT_DEPS.index(name_of(l))
    )
    rest = [l for l in lines if name_of(l) not in WITHOUT_DEPS]

    for line in heavy:
        pip("--no-deps", line)
        for req in importlib.metadata.requires(name_of(line)) or []:
            if "extra ==" in req or name_of(req) in SKIPPED:
                continue
            # pip evaluates the requirement's platform markers itself
            pip(req)
    pip(*rest)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__.rsplit("Usage: ", 1)[1])
    main(sys.argv[1])
