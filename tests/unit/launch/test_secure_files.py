"""The secure mode's credentials are readable by their owner only, also where the folder and
its files were there before with wider modes."""

from __future__ import annotations

import stat

from launch.secure import write_secure_configs


def mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_credentials_are_private_even_in_a_folder_and_files_that_were_there_before(tmp_path):
    folder = tmp_path / "secure"
    folder.mkdir(mode=0o755)
    folder.chmod(0o755)
    (folder / "users.txt").write_text("old")
    (folder / "users.txt").chmod(0o644)
    configs = write_secure_configs(folder, "robot", {"a": ["b"], "b": ["a"]}, ["tcp/127.0.0.1:7447"])
    assert mode(folder) == 0o700
    files = [folder / "users.txt", configs.router, *configs.clients.values()]
    assert {path.name: mode(path) for path in files} == {path.name: 0o600 for path in files}
