import pytest

from ml.redact import redact


@pytest.mark.parametrize(("given", "want"), [
    ("https://alice:s3cr%40t@mlflow.example.org:5000/api?x=1",
     "https://alice:***@mlflow.example.org:5000/api?x=1"),
    ("postgresql://mlflow:pw@db/mlflow", "postgresql://mlflow:***@db/mlflow"),
    ("s3://bucket/dvc?X-Amz-Signature=abc&region=eu&X-Amz-Credential=AKIA1%2F2",
     "s3://bucket/dvc?X-Amz-Signature=***&region=eu&X-Amz-Credential=***"),
    ("https://host/p?Access_Token=t0k&api_key=k&sig=s#frag", "https://host/p?Access_Token=***&api_key=***&sig=***#frag"),
    ("https://bob@host/repo.git", "https://bob@host/repo.git"),  # no password: nothing to hide
    ("sqlite:////tmp/ws/mlflow.db", "sqlite:////tmp/ws/mlflow.db"),  # not rewritten
    ("/srv/dvc-remote", "/srv/dvc-remote"),
    ("mlflow      https://u:pw@h/x and ssh://git:pw2@h2/y", "mlflow      https://u:***@h/x and ssh://git:***@h2/y"),
])
def test_redact_masks_url_passwords_and_secret_query_values(given, want):
    assert redact(given) == want


def test_redact_masks_params_named_like_secrets():
    assert redact("abc", "label.api_key") == "***"
    assert redact("abc", "db.Password") == "***"
    assert redact("abc", "auth.token") == "***"
    assert redact("", "auth.token") == ""  # unset stays visibly unset
    assert redact("0.1", "token.lr") == "0.1"  # only the last component counts
