import os
import stat

import pytest

from sb3_hjsafe.common.utils import atomic_path, write_text_atomic


def test_atomic_write_replaces_only_on_success_and_keeps_the_usual_mode(tmp_path):
    target = write_text_atomic(tmp_path / "a.txt", "first")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(os.stat(target).st_mode) == 0o666 & ~umask  # not mkstemp's private 0600
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half written")
        raise RuntimeError("interrupted")
    assert target.read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no temporary file left behind
