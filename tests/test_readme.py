"""The README's Python example runs as written (paths pointed at a small built world)."""

import re
from pathlib import Path

from cam4docc import io

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_python_example_runs(small_built_world, tmp_path, monkeypatch):
    built = small_built_world
    (code,) = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    monkeypatch.chdir(tmp_path)
    exec(compile(code.replace('"/data/cam4docc"', repr(str(built))), "README.md", "exec"), {})
    written = sorted(p.stem for p in (tmp_path / "preds" / "static").glob("*.npz"))
    assert written == io.list_sequences(built, "val") and written


def documented_commands() -> list[tuple[str, str, bool]]:
    """(file, command line, elided) of every ``cam4docc ...`` line in a code block of the README
    and docs, continuation lines joined and comments dropped; ``elided``: it says ``...``."""
    root = README.parent
    commands = []
    for path in [README, *sorted((root / "docs").glob("*.md")), root / "cam4docc" / "models" / "README.md"]:
        blocks = re.split(r"^```.*$", path.read_text(), flags=re.M)[1::2]  # the text between fences
        for block in blocks:
            text = re.sub(r"\\\n\s*", " ", block)
            for line in text.splitlines():
                line = re.sub(r"\s#.*", "", line).strip()
                if "cam4docc " in line and not line.startswith(("from ", "import ", "python ")):
                    command = line[line.index("cam4docc ") + len("cam4docc "):]
                    commands.append((path.name, command.replace("[", "").replace("]", ""), "..." in command))
    return commands


def test_every_documented_command_parses():
    """Each command the docs show names existing options and well-formed overrides; a complete
    one (no ``...``) parses as written."""
    import shlex

    from cam4docc.arguments import check_overrides
    from cam4docc.cli import build_parser

    commands = documented_commands()
    assert len(commands) > 20
    for name, command, elided in commands:
        # a choice written {1,2,3,4} or mean|paper|pooled: its first
        argv = [re.split(r"[,|]", a.strip("{}"))[0] for a in shlex.split(command) if a != "..."]
        parser = build_parser(argv)
        sub = parser._subparsers._group_actions[0].choices[argv[0]]
        flags = [a.split("=")[0] for a in argv if a.startswith("-")]
        assert all(flag in sub._option_string_actions for flag in flags), (name, command)
        if elided:
            continue
        try:
            args, extra = parser.parse_known_args(argv)
        except SystemExit as error:
            raise AssertionError(f"{name}: `cam4docc {command}` does not parse") from error
        assert all("=" in o and not o.startswith("-") for o in extra), (name, command, extra)
        check_overrides([*getattr(args, "overrides", []), *extra], getattr(args, "override_sections", ()))
