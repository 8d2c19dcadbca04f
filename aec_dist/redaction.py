"""What of a storage URI is written down (run.json, checkpoints, the status): its userinfo and
every query value outside an allow-list are replaced, so a secret in a URI stays in memory."""

from __future__ import annotations

PERSISTED_URI_OPTIONS = frozenset({"endpoint_override", "scheme", "region", "allow_bucket_creation",
                                   "allow_bucket_deletion", "default_bucket_location", "project_id",
                                   "force_virtual_addressing", "background_writes", "anonymous",
                                   "connect_timeout", "request_timeout", "retry_limit_seconds"})
"""Storage URI options (pyarrow's) written to run.json, checkpoints and the status as they are;
any other option's value is persisted as <redacted> (an allow-list: a new option that carries
a secret is not written anywhere by default)."""
REDACTED = "<redacted>"


def redacted_uri(uri: str) -> str:
    """A URI with its userinfo and every query value outside PERSISTED_URI_OPTIONS redacted."""
    if "://" not in uri:
        return uri
    from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

    parts = urlsplit(uri)
    netloc = parts.netloc.rsplit("@", 1)[-1] if "@" in parts.netloc else parts.netloc
    netloc = f"{REDACTED}@{netloc}" if "@" in parts.netloc else netloc
    query = urlencode([(k, v if k in PERSISTED_URI_OPTIONS else REDACTED)
                       for k, v in parse_qsl(parts.query, keep_blank_values=True)], safe=":<>/")
    return urlunsplit((parts.scheme, netloc, parts.path, query, parts.fragment))
