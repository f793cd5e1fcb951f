"""The documentation: generated figures equal what docs/data gives, broken inputs are named, the
observation tables agree with the code's layout, and the docs point only at files the project ships."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from benchmarks import docs as gen
from benchmarks.cli import main

ROOT = gen.ROOT
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _checkout(tmp_path: Path) -> Path:
    """A copy of the documents and their data (README.md, docs/*.md, docs/data/*.json)."""
    root = tmp_path / "repo"
    (root / "docs").mkdir(parents=True)
    shutil.copy(ROOT / "README.md", root / "README.md")
    for p in (ROOT / "docs").glob("*.md"):
        shutil.copy(p, root / "docs" / p.name)
    shutil.copytree(ROOT / gen.DATA, root / gen.DATA)
    return root


# ------------------------------------------------------------------------------ (a) committed = generated
def test_committed_blocks_equal_what_docs_data_gives():
    assert gen.check_docs(ROOT) == []


def test_cli_check_passes_on_the_checkout(capsys):
    assert main(["docs", "--check"]) == 0
    assert "matches" in capsys.readouterr().out


def test_every_registered_block_is_used_once():
    names = []
    for path in DOCS:
        names += [n for n, _, _ in gen._spans(path.read_text(encoding="utf-8"), str(path))]
    assert sorted(names) == sorted(gen.BLOCKS)


def test_rewriting_from_docs_data_changes_nothing(tmp_path):
    root = _checkout(tmp_path)
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    assert gen.update_docs(root) == []
    assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before


def test_from_benchmark_outputs_copies_and_rewrites(tmp_path):
    """``--from``: the benchmark layout of SOURCES is read, copied to docs/data, and the blocks follow."""
    root = _checkout(tmp_path)
    out = tmp_path / "out"
    for src in gen.SOURCES:
        if not src.checkpoint:
            (out / src.path).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(root / gen.DATA / f"{src.name}.json", out / src.path)
    doc = json.loads((out / "compare/compare.json").read_text())
    doc["controllers"]["dlpc"]["mean_consensus_error"] = 12.3456
    (out / "compare/compare.json").write_text(json.dumps(doc))
    written = gen.update_docs(root, out=out, figures=False)
    assert root / gen.DATA / "compare-case3.json" in written
    assert json.loads((root / gen.DATA / "compare-case3.json").read_text())["controllers"]["dlpc"][
        "mean_consensus_error"] == 12.3456
    assert "12.346" in (root / "docs" / "dlpc.md").read_text()
    assert gen.check_docs(root) == []


# ------------------------------------------------------------------------------- (b) broken inputs named
def test_missing_data_file_is_named(tmp_path):
    root = _checkout(tmp_path)
    (root / gen.DATA / "timing.json").unlink()
    with pytest.raises(gen.DocsError, match=r"docs/data/timing\.json: missing"):
        gen.check_docs(root)


@pytest.mark.parametrize("text, message", [
    ("{not json", "not valid JSON"),
    ('{"profile": "seed"}', "lacks"),
    ('[1, 2]', "expected a JSON object"),
])
def test_malformed_data_file_is_named(tmp_path, text, message):
    root = _checkout(tmp_path)
    (root / gen.DATA / "reproduce-seed.json").write_text(text)
    with pytest.raises(gen.DocsError, match=rf"docs/data/reproduce-seed\.json: .*{message}"):
        gen.check_docs(root)


def _set(doc: dict, keys: tuple, value) -> None:
    for k in keys[:-1]:
        doc = doc[k]
    doc[keys[-1]] = value


@pytest.mark.parametrize("name, keys, value, message", [
    ("reproduce-seed", ("solver",), "fast", "expected a reproduction with profile seed"),  # the SQP run
    ("compare-case3", ("controllers", "nmpc", "iae", "robot_0", "x"), None, ".*must be a finite number"),
])
def test_a_doctored_data_file_is_refused_naming_it(tmp_path, name, keys, value, message):
    root = _checkout(tmp_path)
    path = root / gen.DATA / f"{name}.json"
    doc = json.loads(path.read_text())
    _set(doc, keys, value)
    path.write_text(json.dumps(doc))
    with pytest.raises(gen.DocsError, match=rf"{name}\.json: {message}"):
        gen.check_docs(root)


def test_missing_benchmark_output_names_the_file_and_the_command(tmp_path):
    with pytest.raises(gen.DocsError, match=r"reproduce/reproduce\.json: missing; make it with "
                                            r"`formation-bench reproduce --timing"):
        gen.read_sources(tmp_path / "out")


def test_cli_reports_a_broken_input_and_writes_nothing(tmp_path, capsys):
    root = _checkout(tmp_path)
    readme = (root / "README.md").read_bytes()
    (root / gen.DATA / "ppo-case3.json").write_text("{")
    assert main(["docs", "--root", str(root)]) == 2
    assert "ppo-case3.json" in capsys.readouterr().err
    assert (root / "README.md").read_bytes() == readme


# ----------------------------------------------------------------------------- (c) hand edits are caught
def test_a_block_edited_by_hand_is_detected(tmp_path, capsys):
    root = _checkout(tmp_path)
    readme = root / "README.md"
    text = readme.read_text()
    inner = gen._spans(text, "README.md")[0]
    block = text[inner[1]:inner[2]]
    edited = re.sub(r"\d\.\d{3}", "9.999", block, count=1)
    assert edited != block
    readme.write_text(text[:inner[1]] + edited + text[inner[2]:])
    problems = gen.check_docs(root)
    assert problems == ["README.md: block 'readme-results' differs from what docs/data gives "
                        "(run `formation-bench docs`)"]
    assert main(["docs", "--check", "--root", str(root)]) == 1
    assert "readme-results" in capsys.readouterr().err
    assert main(["docs", "--root", str(root)]) == 0  # rewriting restores it
    assert gen.check_docs(root) == []


def test_a_removed_block_is_detected(tmp_path):
    root = _checkout(tmp_path)
    path = root / "docs" / "ppo.md"
    text = path.read_text()
    path.write_text(re.sub(r"<!-- generated: ppo-case3 .*?<!-- end generated -->\n", "", text, flags=re.DOTALL))
    assert "block 'ppo-case3' is in no document (README.md, docs/*.md)" in gen.check_docs(root)


@pytest.mark.parametrize("doc, message", [
    ("<!-- generated: nonsense (formation-bench docs) -->\n<!-- end generated -->\n",
     r"x\.md:1: unknown block 'nonsense'"),
    ("a\n<!-- generated: ppo-case3 (formation-bench docs) -->\ntext\n", r"x\.md:2: block 'ppo-case3' has no"),
    ("<!-- end generated -->\n", r"x\.md:1: .* without a begin marker"),
    ("<!-- generated: ppo-case3 (formation-bench docs) -->\n<!-- generated: nmpc-timing (formation-bench docs) -->\n",
     r"x\.md:1: block 'ppo-case3' is not closed"),
    ("text <!-- end generated -->\n", r"x\.md:1: a block marker must stand alone"),
])
def test_broken_markers_name_the_file_and_line(doc, message):
    with pytest.raises(gen.DocsError, match=message):
        gen._spans(doc, "x.md")


def test_markers_inside_fenced_code_are_text():
    doc = "```\n<!-- generated: NAME (formation-bench docs) -->\n<!-- end generated -->\n```\n"
    assert gen._spans(doc, "x.md") == []


# ------------------------------------------------------------------- (d) observation tables = ObsLayout
def test_observation_tables_match_the_layout():
    from formation_env.layout import OBS_LEADER, OBS_NEARBY, OBS_NEIGHBOUR, OBS_OBSTACLE, OBS_OWN

    assert (OBS_OWN, OBS_LEADER, OBS_NEIGHBOUR, OBS_OBSTACLE, OBS_NEARBY) == (10, 9, 8, 4, 5)
    assert gen.check_observation_table(ROOT) == []


def test_env_module_docstring_table_is_checked_too():
    import importlib

    doc = importlib.import_module("formation_env.env").__doc__  # the module: `formation_env.env` is a function
    assert "## Observation" in doc
    assert gen.observation_table_problems(doc, "env.py") == []


@pytest.mark.parametrize("old, new, message", [
    ("| 8:10 |", "| 8:11 |", r"own rows cover 0:11 .* ObsLayout has 0:10"),
    ("| 10:19 |", "| 10:18 |", r"leader rows cover 10:18"),
    ("19:19+8K", "19:19+9K", r"neighbours rows cover 19:28 \(K=1"),
    ("…+4M", "…+5M", r"obstacles rows cover"),
    ("…+5R", "…+4R", r"nearby rows cover"),
    ("`mask, c_k − p_i (2), d_safe,k`", "`mask, c_k − p_i (2)`",
     r"obstacles\) lists 3 values, the layout's width is 4"),
    ("broadcast velocity [ẋ_L, ẏ_L, θ̇_L]", "broadcast velocity [ẋ_L, ẏ_L]",
     r"lists 8 values, the layout's width is 9"),
    ("| 2:4 |", "| 2:3 |", r"own rows are .*'2:3'.* lie at \['0:2', '2:4'"),
])
def test_a_doctored_observation_table_is_rejected(old, new, message):
    text = (ROOT / "docs" / "env.md").read_text(encoding="utf-8")
    assert old in text
    problems = gen.observation_table_problems(text.replace(old, new, 1), "docs/env.md")
    assert any(re.search(message, p) for p in problems), problems


def test_observation_blocks_out_of_order_are_rejected():
    text = (ROOT / "docs" / "env.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("| 19:19+8K"))
    lines[i], lines[i + 1] = lines[i + 1], lines[i]  # obstacle slots before neighbour slots
    problems = gen.observation_table_problems("\n".join(lines), "docs/env.md")
    assert any("order" in p for p in problems), problems


def test_obs_dim_sentence_matches_the_env():
    import formation_env

    env = formation_env.parallel_env(scenario="case3")
    assert env.obs_dim == env.layout.size == 55
    text = (ROOT / "docs" / "env.md").read_text(encoding="utf-8")
    assert gen.obs_dim_problems(text, "docs/env.md") == []
    assert gen.obs_dim_problems(text.replace("55 on `case3`", "35 on `case3`"), "docs/env.md")
    assert gen.obs_dim_problems(text.replace(" + 5R`", "`"), "docs/env.md")


# ------------------------------------------------------------------------------ published values, prose
def test_published_values_come_from_one_table():
    from benchmarks.compare import PUBLISHED_TABLE8
    from benchmarks.reproduce import PUBLISHED

    assert {a: (v["x"], v["y"]) for a, v in PUBLISHED_TABLE8["nmpc"].items()} == dict(PUBLISHED["3"])
    rendered = gen.render_blocks(gen.load_data(ROOT / gen.DATA))
    assert "0.067, 0.092" in rendered["dlpc-case3"]


def test_readme_has_a_results_table_and_stays_short():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    assert "<!-- generated: readme-results (formation-bench docs) -->" in text
    assert "docs/results.md" in text and "docs/fidelity.md" in text


def test_docs_name_no_unshipped_reference():
    for path in DOCS:
        text = path.read_text(encoding="utf-8")
        assert not re.search(r"recipe", text, re.IGNORECASE), path
        assert "shared/" not in text, path


def test_every_relative_link_points_at_a_shipped_file():
    link = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
    for path in DOCS:
        for target in link.findall(path.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+://", target):
                continue
            assert (path.parent / target).exists(), f"{path.relative_to(ROOT)}: {target}"


def test_fidelity_has_the_sections_the_code_points_at():
    text = (ROOT / "docs" / "fidelity.md").read_text(encoding="utf-8")
    for n, title in enumerate(["Robot and plant", "Case studies 1 and 2", "Case study 3",
                               "One control step as the published code runs it", "The metric of the tables",
                               "Reference values"], start=1):
        assert f"## {n}. {title}" in text
    step4 = text[text.index("## 4."):text.index("## 5.")]
    for k in range(1, 8):
        assert re.search(rf"^{k}\. \*\*", step4, re.MULTILINE), f"§4 step {k}"
