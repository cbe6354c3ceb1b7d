"""The code as a reader meets it: the files a reader starts with stay within their line caps (code that serves
only the tools belongs in benchmarks/, not in common.py), and common.py's reading guide names its sections."""

import ast
import os
import re

import pytest

from helpers import ROOT

LINE_CAPS = {"common.py": 1600, "reinforce.py": 420}


def read(path):
    with open(os.path.join(ROOT, path)) as f:
        return f.read()


@pytest.mark.parametrize("path, cap", sorted(LINE_CAPS.items()))
def test_files_stay_within_their_line_caps(path, cap):
    lines = len(read(path).splitlines())
    assert lines <= cap, f"{path} has {lines} lines, more than its cap of {cap}"


def test_the_reading_guide_of_common_names_its_sections_in_order():
    text = read("common.py")
    sections = re.findall(r"^# == (\d\. .+?) =+$", text, flags=re.M)  # "1. Environments, generators, fixed datasets"
    assert [s.split(".")[0] for s in sections] == [str(i) for i in range(1, len(sections) + 1)] and len(sections) >= 5
    guide = ast.get_docstring(ast.parse(text))
    where = [guide.find(f"  {section}") for section in sections]
    assert -1 not in where and where == sorted(where), f"the module docstring does not list {sections} in order"
