"""Credentials are masked before anything is logged or shown."""

from __future__ import annotations

import logging

import pytest

from agloc.redact import MASK, RedactingFilter, redact


@pytest.mark.parametrize(
    "text",
    [
        "using key AKIAIOSFODNN7EXAMPLE for upload",
        "aws_secret_access_key=wJalrXUtnFEMI/K7MDENG/bPxRfiCYEXAMPLEKEY",
        "https://bucket.s3.amazonaws.com/x?X-Amz-Signature=abcdef0123456789&X-Amz-Credential=AKIA/x",
        "https://user:hunter2secret@example.org/tiles/index.geojson",
        '{"password": "pa55word!"}',
    ],
)
def test_patterns_masked(text: str) -> None:
    out = redact(text)
    assert MASK in out
    for secret in ("AKIAIOSFODNN7EXAMPLE", "wJalrXUtnFEMI", "abcdef0123456789", "hunter2secret", "pa55word!"):
        assert secret not in out


def test_secret_environment_values_masked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AGLOC_TEST_SECRET_TOKEN", "s3cr3t-planted-value")
    assert "s3cr3t-planted-value" not in redact("the value s3cr3t-planted-value leaked")


def test_plain_text_untouched() -> None:
    msg = "registered submap 12: rmse 0.031 m, https://example.org/tiles/a.laz"
    assert redact(msg) == msg


def test_logging_filter(caplog: pytest.LogCaptureFixture) -> None:
    lg = logging.getLogger("agloc.test_redact")
    lg.addFilter(RedactingFilter())
    with caplog.at_level(logging.INFO, logger="agloc.test_redact"):
        lg.info("key %s", "AKIAIOSFODNN7EXAMPLE")
    assert "AKIAIOSFODNN7EXAMPLE" not in caplog.text


def test_handlers_redact_records_of_child_loggers() -> None:
    import io

    from agloc.redact import install_log_redaction

    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    parent = logging.getLogger("agloc_redact_parent")
    parent.addHandler(handler)
    parent.setLevel(logging.INFO)
    try:
        install_log_redaction(drop_prefixes=("noise:",))
        logging.getLogger("agloc_redact_parent.child").info("secret key AKIAIOSFODNN7EXAMPLE here")
        logging.getLogger("agloc_redact_parent.child").info("noise: dropped")
    finally:
        parent.removeHandler(handler)
    assert "AKIAIOSFODNN7EXAMPLE" not in stream.getvalue() and MASK in stream.getvalue()
    assert "noise:" not in stream.getvalue()
