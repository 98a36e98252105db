"""What the README and docs name exists: manifests, pipelines, docs, commands' files."""

import re
import subprocess

from helpers import REPO


def _docs() -> dict[str, str]:
    files = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    return {str(p.relative_to(REPO)): p.read_text() for p in files}


def test_every_repository_file_the_docs_name_exists():
    pattern = re.compile(
        r"(?<![\w/.-])((?:manifests|pipelines|benchmarks|docs|xspine_data/recipes)/[\w./-]+\.(?:csv|toml|py|md|png))"
    )
    policies = (REPO / "docs" / "policies.md").read_text()
    table = policies[policies.index("## Removed variants") :].split("\n## ")[0]
    removed = set(re.findall(r"^\| `(pipelines/[\w.-]+\.toml)` \|", table, re.M))  # named where to get them back
    assert removed and not [p for p in removed if (REPO / p).exists()], removed
    missing = {}
    for name, text in _docs().items():
        for path in set(pattern.findall(text)):
            if not (REPO / path).exists() and path not in removed:
                missing.setdefault(name, []).append(path)
    assert not missing, missing


def test_no_file_refers_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True).stdout.split()
    outside = re.compile(r"\.\./shared|\b(?:DESIGN|PAPER|REFERENCE|STYLE)\.md\b")
    hits = []
    for f in tracked:
        if f.endswith((".py", ".md", ".toml", ".csv", ".txt")) and f != "tests/test_docs.py":
            if outside.search((REPO / f).read_text(errors="replace")):
                hits.append(f)
    assert not hits, hits


def test_the_generated_files_are_ignored():
    ignored = (REPO / ".gitignore").read_text().split()
    for entry in ("/runs/", "/eval/", "/report/", "/xspine-store*/", "/logs/", "/diagnose/"):
        assert entry in ignored


def test_every_figure_in_docs_is_written_there_by_a_documented_command():
    """Each PNG (and table) in docs/ is the output of a command the docs or a benchmark's usage
    show: ``--figure docs/NAME``, ``--out-png docs/NAME`` or a ``cp`` of a benchmark's table."""
    texts = list(_docs().values()) + [p.read_text() for p in sorted((REPO / "benchmarks").glob("*.py"))]
    written = re.compile(r"(?:--figure|--out-png|--replot \S+|cp \S+) docs/([\w.-]+\.(?:png|parquet))")
    named = {m for text in texts for m in written.findall(text)}
    files = {p.name for ext in ("png", "parquet") for p in (REPO / "docs").glob(f"*.{ext}")}
    assert files and not files - named, sorted(files - named)
    for name, text in _docs().items():  # and every figure the docs show is in docs/
        shown = re.findall(r"!\[[^\]]*\]\(([\w.-]+\.png)\)", text)
        assert all((REPO / "docs" / f).exists() for f in shown), (name, shown)
