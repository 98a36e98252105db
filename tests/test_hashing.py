"""Keys: canonical, stable across processes; digests independent of storage layout."""

import subprocess
import sys

import numpy as np
import pytest

from xspine_data.store.hashing import artifact_key, canonical_json, content_digest


def test_canonical_json_ignores_key_order_and_tuples():
    assert canonical_json({"b": 1, "a": (1, 2)}) == canonical_json({"a": [1, 2], "b": 1}) == '{"a":[1,2],"b":1}'


def test_canonical_json_refuses_nan():
    with pytest.raises(ValueError):
        canonical_json({"x": float("nan")})


def test_key_is_sha256_of_canonical_json():
    import hashlib

    k = artifact_key("import", "1", {"spacing_mm": 0.5}, {"ct": "abc"})
    expected = hashlib.sha256(
        b'{"inputs":{"ct":"abc"},"params":{"spacing_mm":0.5},"stage":"import","version":"1"}'
    ).hexdigest()
    assert k == expected


def test_key_stable_across_processes():
    code = (
        "from xspine_data.store.hashing import artifact_key; "
        "print(artifact_key('import','1',{'b':2,'a':1.5},{'ct':'x'}))"
    )
    keys = {
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
        for _ in range(2)
    }
    keys.add(artifact_key("import", "1", {"a": 1.5, "b": 2}, {"ct": "x"}))
    assert len(keys) == 1


def test_key_changes_with_every_part():
    base = artifact_key("import", "1", {"a": 1}, {"ct": "x"})
    assert (
        len(
            {
                base,
                artifact_key("plan", "1", {"a": 1}, {"ct": "x"}),
                artifact_key("import", "2", {"a": 1}, {"ct": "x"}),
                artifact_key("import", "1", {"a": 2}, {"ct": "x"}),
                artifact_key("import", "1", {"a": 1}, {"ct": "y"}),
            }
        )
        == 5
    )


def test_content_digest_sees_dtype_shape_and_values():
    a = np.arange(6, dtype=np.int16)
    d = content_digest([("a", a)], {})
    assert d == content_digest([("a", a.copy())], {})
    assert d != content_digest([("a", a.astype(np.int32))], {})
    assert d != content_digest([("a", a.reshape(2, 3))], {})
    b = a.copy()
    b[3] += 1
    assert d != content_digest([("a", b)], {})
    assert d != content_digest([("a", a)], {"x": 1})
