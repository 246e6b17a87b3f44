"""The labelling tasks, run as plain functions (``.fn``), and their artifact markdown."""


from ml.config import LabelParams
from ml.labeling import contact_sheet
from tasks.labeling import label_images, sheet_markdown


def test_task_wrappers_run_as_plain_functions(sim_sessions, tmp_path):
    session = sim_sessions["gear"]
    results = label_images.fn(session.images(), session.empty_image, LabelParams())
    assert len(results) == 6
    text = sheet_markdown(results, contact_sheet(results, tmp_path / "s.jpg"), "gear")
    assert text.startswith("# gear") and "data:image/jpeg;base64," in text
