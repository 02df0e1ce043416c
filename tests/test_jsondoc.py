"""JSON documents read back with one-line errors: model headers, session manifests, calibration files and the
report's capture summary all go through cbm.io.jsondoc."""

from __future__ import annotations

import pytest

from cbm.errors import InputError
from cbm.io.jsondoc import read_json_object


def test_object_read_and_bad_documents_named(tmp_path):
    good = tmp_path / "a.json"
    good.write_text('{"schema": "x", "n": 2}', encoding="utf-8")
    assert read_json_object(good) == {"schema": "x", "n": 2}
    for name, text, what in (("b.json", "{not json", "not valid JSON"), ("c.json", "[1, 2]", "expected a JSON object"),
                             ("d.json", b"\xff\xfe{", "not valid JSON")):
        p = tmp_path / name
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        with pytest.raises(InputError) as e:
            read_json_object(p)
        assert str(e.value).startswith(f"{p}: {what}") and "\n" not in str(e.value)
    with pytest.raises(KeyError, match="c.json"):
        read_json_object(tmp_path / "c.json", KeyError)


def test_session_manifest_that_is_not_an_object(tmp_path):
    from cbm.io.report import session_summary
    from cbm.io.session import SessionError, read_manifest

    (tmp_path / "manifest.json").write_text("[]", encoding="utf-8")
    with pytest.raises(SessionError, match="expected a JSON object"):
        read_manifest(tmp_path)
    # the report says why the capture summary is missing instead of failing
    mp = tmp_path / "manifest.json"
    assert session_summary(tmp_path) == {"warnings": [f"{mp}: expected a JSON object, got list"]}
