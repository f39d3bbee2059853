"""The README's claims that a test can check: its usage example runs, and CI runs its test command."""
import re
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_usage_example_runs_and_trains():
    code = re.search(r"## Usage\n\n```python\n(.*?)```", README, re.S).group(1)
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)
    assert namespace["out"].radiance.shape == (4, 32, 32, 3)
    assert namespace["out"].transmittance.shape == (4, 32, 32)
    assert float(namespace["density"].grad.abs().sum()) > 0


def test_ci_runs_the_readme_test_command():
    commands = re.search(r"```bash\n(.*?)```", README, re.S).group(1).strip().splitlines()
    assert len(commands) == 2 and "torchvol fit" in commands[0] and "pytest" in commands[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1] in ci.splitlines()


def test_ci_requires_everything_it_tests():
    """.ci/run sets the flags under which a missing extension or Mitsuba fails the run, and under
    which any skipped or deselected test fails it too (tests/conftest.py)."""
    ci = (ROOT / ".ci" / "run").read_text()
    exports = [line for line in ci.splitlines() if line.startswith("export ")]
    assert any("TORCHVOL_REQUIRE_EXTENSION=1" in line and "TORCHVOL_REQUIRE_MITSUBA=1" in line for line in exports)

