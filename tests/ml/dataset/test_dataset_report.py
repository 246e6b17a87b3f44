import subprocess
import sys

from ml.dataset.report import history_text, status_text
from tests.ml.dataset.test_dataset_versioning import add_session


def test_status_names_the_version_and_counts_boxes_per_class(repo, tmp_path, image_factory):
    version = add_session(repo, tmp_path, image_factory, "s1", n=3, label="pear")
    lines = status_text(repo).splitlines()
    assert lines[0].startswith(f"clean at {version}")
    assert "3 images, 3 boxes" in lines
    assert any(line.split()[:2] == ["pear", "3"] for line in lines), lines


def test_history_lists_versions_newest_first(repo, tmp_path, image_factory):
    first = repo.current_version()
    second = add_session(repo, tmp_path, image_factory, "s1")
    rows = history_text(repo).splitlines()
    assert [row.split()[0] for row in rows] == [second, first]
    assert rows[0].endswith("data: import s1")


def test_a_glance_at_the_data_imports_no_prefect():
    code = "import sys, ml.dataset.report; assert 'prefect' not in sys.modules, 'prefect imported'"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
