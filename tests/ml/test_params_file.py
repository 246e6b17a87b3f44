import inspect
from pathlib import Path

import yaml

from ml import config
from ml.params_file import render_defaults

REPO_PARAMS = Path(__file__).resolve().parents[2] / "params.yaml"


def test_the_committed_params_file_is_the_rendering_of_ml_config_comments_included():
    assert REPO_PARAMS.read_text() == render_defaults(), (
        "params.yaml differs from ml/config.py: edit ml/config.py, then run python tools/write_params.py")


def test_the_rendering_reads_back_as_the_defaults():
    assert config.parse_params(yaml.safe_load(render_defaults())) == config.Params()


def test_a_short_comment_goes_beside_its_key_a_long_one_and_a_run_of_lines_above():
    source = inspect.getsource(config)
    bare = "    unknown_kinds: int = Field(default=20, ge=0)"
    [line] = [line for line in source.splitlines() if line.startswith(bare)]

    def rendered(replacement: str) -> str:
        return render_defaults(source.replace(line + "\n", replacement + "\n"))

    assert "\n  unknown_kinds: 20  # how many\n" in rendered(bare + "  # how many")
    long_comment = "x" * 61
    assert f"\n  # {long_comment}\n  unknown_kinds: 20\n" in rendered(f"    # {long_comment}\n{bare}")
    assert "\n  # one\n  # two\n  unknown_kinds: 20\n" in rendered(f"    # one\n{bare}  # two")
    assert "\n  unknown_kinds: 20\n" in rendered(bare)


def test_every_knob_says_what_it_is():
    without = [line.split(":")[0].strip() for line, above in _key_lines_with_context(render_defaults())
               if "#" not in line and not above.lstrip().startswith("#")]
    assert without == []


def _key_lines_with_context(text: str) -> list[tuple[str, str]]:
    """(a key's line, the line above it) for every key inside a section."""
    lines = text.splitlines()
    return [(line, lines[i - 1]) for i, line in enumerate(lines) if line.startswith("  ") and i > 0]
