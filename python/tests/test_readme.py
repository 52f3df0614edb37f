"""The Python examples of crates/docir-py/README.md run as written (the crate's Rust side has
no doctest: its usage example is Python)."""

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[2] / "crates" / "docir-py" / "README.md"


def test_the_readme_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "no python example in the README"
    for code in blocks:
        exec(compile(code, str(README), "exec"), {})
