import subprocess
import sys

from cam4docc.versions import torch_pair_problem


def test_torch_and_torchvision_pair_by_minor_version():
    assert torch_pair_problem("2.14.1", "0.29.1") is None
    assert torch_pair_problem("2.14.1+cu128", "0.29.0+cu128") is None
    assert torch_pair_problem("2.4.0", "0.19.1") is None
    problem = torch_pair_problem("2.14.1", "0.28.0")
    assert "0.29" in problem and "0.28.0" in problem and "\n" not in problem
    assert torch_pair_problem("3.0.0", "0.1.0") is None  # a future scheme: not ours to judge


def test_a_mismatched_pair_fails_at_import_in_one_line():
    code = ("import importlib.metadata as m; real = m.version\n"
            "m.version = lambda name: '0.28.0' if name == 'torchvision' else real(name)\n"
            "import cam4docc")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1].startswith("ImportError: cam4docc: torchvision 0.28.0 does not match")
