"""The files a new user and a citing author look for (issue 30): a LICENSE that matches the
package's declared license, a CITATION.cff citing the paper, and a README that cites the
paper by title and authors rather than pointing at a file outside the repository."""

from __future__ import annotations

from pathlib import Path

import tomllib
import yaml

ROOT = Path(__file__).resolve().parent.parent
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
TITLE = ("Versatile and Generalizable Manipulation via Goal-Conditioned Reinforcement Learning with "
         "Grounded Object Detection")
AUTHORS = ["Huiyi Wang", "Colin Bellinger", "Fahim Shahriar", "Alireza Azimi", "Gautham Vasan", "Rupam Mahmood"]


def _words(text: str) -> str:
    return " ".join(text.replace(">", " ").replace("*", " ").split())


def test_the_license_file_is_the_license_the_package_declares() -> None:
    assert PROJECT["license"] == "MIT"
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License\n")
    assert "Permission is hereby granted, free of charge" in text and "Copyright (c)" in text


def test_citation_cff_cites_the_paper_and_matches_the_package() -> None:
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0" and cff["type"] == "software"
    assert str(cff["version"]) == PROJECT["version"] and cff["license"] == PROJECT["license"]
    paper = cff["preferred-citation"]
    assert _words(paper["title"]) == TITLE
    assert [f"{a['given-names']} {a['family-names']}" for a in paper["authors"]] == AUTHORS
    assert paper["year"] == 2024


def test_the_readme_cites_the_paper_and_points_at_nothing_outside_the_repository() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "../shared" not in readme and "paper.tex" not in readme
    flat = _words(readme)
    assert TITLE in flat
    assert ", ".join(AUTHORS) in flat
    assert "CITATION.cff" in readme and "LICENSE" in readme
