"""Secrets out of what objreg prints, logs and stores: URL passwords, secret query values, and
params named like secrets. No heavy imports: the dataset layer uses it in its error messages."""

from __future__ import annotations

import re
from urllib.parse import unquote

REDACTED = "***"
_URL = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*://[^\s'\"<>]+")
# query parameter names holding credentials: ?token=, X-Amz-Signature=, api_key=, Azure's sig=
_SECRET_QUERY = re.compile(r"token|key|secret|passw(or)?d|signature|credential|^sig$", re.IGNORECASE)
_SECRET_PARAM = re.compile(r"password|secret|token|api_key", re.IGNORECASE)


def _redact_query(query: str) -> str:
    """``a=1&token=x`` -> ``a=1&token=***``; other pairs are kept byte for byte."""
    pairs = []
    for pair in query.split("&"):
        name, eq, _ = pair.partition("=")
        pairs.append(f"{name}={REDACTED}" if eq and _SECRET_QUERY.search(unquote(name)) else pair)
    return "&".join(pairs)


def _redact_url(url: str) -> str:
    """One URL with its userinfo password and secret-looking query values masked.

    String surgery rather than urlsplit/urlunsplit, which would rewrite ``sqlite:///x`` and
    fails on odd hosts; the authority ends at the first ``/``, ``?`` or ``#`` (RFC 3986).
    """
    scheme, _, rest = url.partition("://")
    end = next((i for i, c in enumerate(rest) if c in "/?#"), len(rest))
    authority, tail = rest[:end], rest[end:]
    userinfo, at, hostport = authority.rpartition("@")
    if at and ":" in userinfo:
        authority = f"{userinfo.split(':', 1)[0]}:{REDACTED}@{hostport}"
    path, question, query = tail.partition("?")
    if question:
        query, hash_, fragment = query.partition("#")
        tail = f"{path}?{_redact_query(query)}{hash_}{fragment}"
    return f"{scheme}://{authority}{tail}"


def redact(text: str, key: str = "") -> str:
    """``text`` safe to log or store as an MLflow param: secrets become ``***``.

    The whole value when the last dotted component of ``key`` names a secret (password, secret,
    token, api_key; e.g. ``label.api_key``); otherwise, in every URL inside ``text``, the
    userinfo password (``https://user:pw@host/p`` -> ``https://user:***@host/p``, the user name
    is kept) and the values of query parameters named like token, key, secret, password,
    signature or credential (``s3://b/k?X-Amz-Signature=ab`` -> ``...?X-Amz-Signature=***``).
    Matching is case-insensitive; an empty value stays empty.
    """
    if key and text and _SECRET_PARAM.search(key.rsplit(".", 1)[-1]):
        return REDACTED
    return _URL.sub(lambda m: _redact_url(m.group(0)), text) if "://" in text else text
