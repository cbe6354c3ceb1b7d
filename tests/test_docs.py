"""The docs cannot rot: every link in README.md and docs/ points at something that exists (a
file:line link at a line that holds its symbol), every documented command names only flags its
program has, the cheap commands run for real at tiny sizes (slow suite), and every generated table in
the docs is its file's exact content, which its script regenerates from the committed raw data."""

import contextlib
import dataclasses
import functools
import glob
import importlib
import io
import os
import re
import runpy
import shlex
import subprocess
import sys

import pytest

from helpers import ROOT

DOCS = ["README.md", *sorted(os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, "docs", "*.md")))]
SCRIPTS = ("reinforce.py", "pomo.py", "grpo.py", "p3o.py", "ppo.py")
LINK = re.compile(r"\[([^\]]*)\]\(([^)\s]+)\)")  # [text](target)
LINE_LINK = re.compile(r"^(?P<path>[^#]+)#L(?P<line>\d+)$")


def read(doc):
    with open(os.path.join(ROOT, doc)) as f:
        return f.read()


def links(doc):
    """(text, target resolved from the repository root, line or None) of every local link."""
    for text, target in LINK.findall(read(doc)):
        if target.startswith(("http://", "https://", "mailto:")) or target.startswith("#"):
            continue
        match = LINE_LINK.match(target)
        path, line = (match["path"], int(match["line"])) if match else (target.split("#")[0], None)
        yield text, os.path.normpath(os.path.join(os.path.dirname(doc), path)), line


def test_the_front_page_is_short_and_links_every_docs_page():
    readme = read("README.md")
    assert len(readme.splitlines()) <= 260
    for page in DOCS[1:]:
        assert f"({page})" in readme, f"README.md does not link {page}"


@pytest.mark.parametrize("doc", DOCS)
def test_every_local_link_exists_and_every_line_link_holds_its_symbol(doc):
    checked = 0
    for text, path, line in links(doc):
        assert os.path.exists(os.path.join(ROOT, path)), f"{doc}: [{text}] -> {path} does not exist"
        if line is not None:
            with open(os.path.join(ROOT, path)) as f:
                lines = f.read().splitlines()
            assert line <= len(lines), f"{doc}: {path}#L{line} is past the end ({len(lines)} lines)"
            symbol = text.strip("`")
            assert re.search(rf"(?<!\w){re.escape(symbol)}(?!\w)", lines[line - 1]), (
                f"{doc}: {path}#L{line} is {lines[line - 1].strip()!r}, not {symbol!r}"
            )
        checked += line is not None
    if doc == "docs/algorithms.md":  # the page that maps the paper's updates to our lines
        assert checked >= 20


# -- the commands ------------------------------------------------------------------------------


def bash_blocks(doc):
    return re.findall(r"```bash\n(.*?)```", read(doc), flags=re.S)


def commands(doc):
    """Each command line of the doc's bash blocks (continuations joined, comments dropped, the
    block's shell variables and `for VAR in ...` loop values expanded, one command per value), split
    at ;, &&, | and &. Yields (command tokens, whether a loop value was put in)."""
    for block in bash_blocks(doc):
        block = block.replace("\\\n", " ")
        variables = dict(re.findall(r'^(\w+)="([^"]*)"', block, flags=re.M))
        loops = {name: values.split() for name, values in re.findall(r"\bfor (\w+) in ([^;]+); do", block)}
        for line in block.splitlines():
            if re.match(r"^\w+=", line) or not line.strip():
                continue
            for name, value in variables.items():
                line = line.replace(f"${name}", value)
            line = re.sub(r"<\(echo [^)]*\)", "CONSTRAINTS", line)  # pip's -c <(echo torch==...)
            line = re.sub(r"\bfor \w+ in [^;]+; do\b|\bdone\b", ";", line)
            expansions = [{}]
            for name, values in loops.items():
                if f"${name}" in line:
                    expansions = [{**e, name: v} for e in expansions for v in values]
            for expansion in expansions:
                expanded = line
                for name, value in expansion.items():
                    expanded = expanded.replace(f"${name}", value)
                try:
                    tokens = shlex.split(expanded, comments=True)
                except ValueError:
                    raise AssertionError(f"{doc}: cannot parse {expanded!r}")
                command = []
                for token in tokens + [";"]:
                    if token in (";", "&&", "|", "&", "||"):
                        if command:
                            yield command, bool(expansion)
                        command = []
                    else:
                        command.append(token)


def program(command):
    """(kind, target, arguments) of a command we can check: ("script", "grpo.py", ...), ("module",
    "benchmarks.solve", ...), ("file", path, ...); None for other programs (pip, sbatch, ...)."""
    words = [w for w in command if not re.match(r"^\w+=", w)]  # VAR=value prefixes
    while words and (words[0] in ("nice", "nohup", "timeout", "-n") or re.fullmatch(r"-?\d+[smh]?", words[0])):
        words = words[1:]  # wrappers: nice -n 10, timeout 600, nohup
    if not words:
        return None
    head = os.path.basename(words[0])
    if head == "torchrun":
        script = next((w for w in words if w.endswith(".py")), None)
        return ("script", script, words[words.index(script) + 1 :]) if script else None
    if head.startswith("python"):
        if words[1:2] == ["-m"]:
            return ("module", words[2], words[3:])
        if len(words) > 1 and words[1].endswith(".py"):
            return ("script" if words[1] in SCRIPTS else "file", words[1], words[2:])
        return None
    if head == "bash" and len(words) > 1:
        return ("file", words[1], words[2:])
    return None


def script_flags(script):
    """Every flag of one of the five scripts, from its Args dataclass (tyro: --name, --no-name for a bool)."""
    namespace = runpy.run_path(os.path.join(ROOT, script), run_name="docs_check")
    flags = {"--help", "-h"}
    for field in dataclasses.fields(namespace["Args"]):
        flag = field.name.replace("_", "-")
        flags.add(f"--{flag}")
        if field.type in (bool, "bool"):
            flags.add(f"--no-{flag}")
    return flags


def module_flags(module):
    """Every option string of a benchmarks module's argparse parser, from its --help, run in-process."""
    out = io.StringIO()
    argv, sys.argv = sys.argv, [module, "--help"]
    try:
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
            importlib.import_module(module).main()
    finally:
        sys.argv = argv
    # only the option lines of argparse's listing ("  -h, --help", "  --envs ENVS ..."), not the
    # docstring above it, whose examples may name flags of other programs
    option_lines = [line for line in out.getvalue().splitlines() if re.match(r"^\s{2,}-", line)]
    return {flag for line in option_lines for flag in re.findall(r"(?<![\w-])(--?[a-zA-Z][\w-]*)", line)}


@functools.cache
def known_flags(kind, target):
    return script_flags(target) if kind == "script" else module_flags(target)


@pytest.mark.parametrize("doc", DOCS)
def test_every_documented_command_names_real_programs_and_flags(doc):
    checked = 0
    for command, _ in commands(doc):
        found = program(command)
        if found is None:
            continue
        kind, target, arguments = found
        if kind == "file":
            assert os.path.exists(os.path.join(ROOT, target)), f"{doc}: {' '.join(command)}: no {target}"
            continue
        if kind == "module" and not target.startswith("benchmarks."):
            continue  # pytest, venv, pip
        flags = known_flags(kind, target)
        for argument in arguments:
            flag = argument.split("=")[0]
            if re.fullmatch(r"--[a-z][\w-]*", flag):  # not a quoted value such as a label "--rl4co (...)"
                assert flag in flags, f"{doc}: `{' '.join(command)}`: {target} has no {flag}"
        checked += 1
    assert checked or not bash_blocks(doc)


# -- the cheap ones, for real -----------------------------------------------------------------

# A script run at a tiny size: these flags, appended, override the documented sizes.
TINY_RUN = (
    "--n-layers 2 --embed-dim 32 --n-heads 4 --batch-size 32 --train-size 64 --epochs 1 --val-size 32 "
    "--test-size 32 --eval-batch-size 32 --device cpu --dtype fp32"
).split()
CHEAP_MODULES = {"benchmarks.solve", "benchmarks.evaluate"}  # seconds on the shipped checkpoints and data


def runnable(kind, target, arguments):
    """A documented command that runs in seconds as written (a module on files that exist), or at a
    tiny size (a training script without --resume or placeholders)."""
    if any("<" in a or "*" in a for a in arguments):
        return False
    if kind == "script":
        return "--resume" not in arguments and "--compile" not in arguments and "--track" not in arguments
    if kind == "module" and target in CHEAP_MODULES:
        suffixes = (".pt", ".tsp", ".vrp", ".pkl", ".npz", ".json", ".png", ".tour", ".sol")
        paths = [a for a in arguments if not a.startswith("-") and ("/" in a or a.endswith(suffixes))]
        if target == "benchmarks.evaluate" and "--files" not in arguments:  # Kool's set: 10,000 unless told
            size = arguments[arguments.index("--test-size") + 1] if "--test-size" in arguments else "10000"
            if int(size) > 1000:
                return False
        outputs = {
            arguments[i + 1] for i, a in enumerate(arguments[:-1]) if a in ("--out", "--write-solutions", "--plot")
        }
        return all(os.path.exists(os.path.join(ROOT, p)) for p in paths if p not in outputs)
    return False


def cheap_commands():
    seen = []
    for doc in DOCS:
        for command, expanded in commands(doc):
            found = program(command)
            if found and not expanded and runnable(*found) and found not in seen:
                seen.append(found)
                yield pytest.param(*found, id=f"{doc}: {' '.join(command)[:80]}")


def test_the_cheap_commands_are_found():
    # the slow test below runs these; a parser change that found none would make it pass vacuously
    found = [param.values for param in cheap_commands()]
    assert len(found) >= 10 and {kind for kind, _, _ in found} == {"script", "module"}


@pytest.mark.slow
@pytest.mark.parametrize("kind, target, arguments", list(cheap_commands()))
def test_cheap_documented_commands_run(tmp_path, kind, target, arguments):
    if kind == "script":
        flags = TINY_RUN + (["--bl-eval-size", "32"] if target == "reinforce.py" else [])
        argv = [sys.executable, target, *arguments, *flags, "--run-dir", str(tmp_path)]
    else:
        # writes go to tmp_path: --out, --write-solutions and --plot take a path of the doc's choosing
        arguments = list(arguments)
        for option in ("--out", "--write-solutions", "--plot"):
            if option in arguments:
                i = arguments.index(option) + 1
                arguments[i] = str(tmp_path / os.path.basename(arguments[i]))
        if target == "benchmarks.evaluate" and "--files" not in arguments:
            arguments += ["--test-size", "64"]  # the first 64 of Kool's set, every mode
        argv = [sys.executable, "-m", target, *arguments]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, env=env, timeout=900)
    if proc.returncode == 2 and "matplotlib" in proc.stderr:
        pytest.skip("--plot needs matplotlib (optional)")
    assert proc.returncode == 0, f"{' '.join(argv)}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"


def test_the_command_check_catches_a_wrong_flag_and_a_missing_file(monkeypatch):
    fake = "```bash\npython grpo.py --env tsp20 --no-such-flag 3\nbash results/none/run.sh\n```\n"
    monkeypatch.setattr(sys.modules[__name__], "read", lambda doc: fake)
    with pytest.raises(AssertionError, match="grpo.py has no --no-such-flag"):
        test_every_documented_command_names_real_programs_and_flags("fake.md")
    fake = fake.replace(" --no-such-flag 3", " --group-size 3")
    with pytest.raises(AssertionError, match="no results/none/run.sh"):
        test_every_documented_command_names_real_programs_and_flags("fake.md")


# -- the generated tables -----------------------------------------------------------------------

# Each findings table the docs show: its committed file and the command (from the repository root) whose
# stdout regenerates it from the committed raw data. The docs hold a file's exact content between
# `<!-- BEGIN <file> -->` and `<!-- END -->`.
GENERATED = {
    "results/bn_ratio/table.md": ["results/bn_ratio/table.py"],
    "results/bn_ratio/summary.md": ["results/bn_ratio/table.py", "summary"],
    "results/search_ranking/table.md": ["results/search_ranking/table.py"],
    "results/fp16_step_size/table.md": ["results/fp16_step_size/table.py"],
    "results/tsp100_collapse/paper_size/epochs.md": ["results/tsp100_collapse/curves.py"],
    "results/tsp100_collapse/paper_size/ablations.md": ["results/tsp100_collapse/ablations.py"],
    "results/large_n/table.md": ["results/large_n/table.py"],
    "results/large_n/gaps.md": ["results/large_n/table.py", "gaps"],
    "results/rl4co_tsp100/table.md": ["results/rl4co_tsp100/table.py"],
    "results/cpu_bf16_quality/table.md": ["results/cpu_bf16_quality/table.py"],
    "results/grpo_vs_p3o/table.md": ["results/grpo_vs_p3o/table.py"],
    "results/cpu/report.md": ["-m", "benchmarks.report", "results/cpu/runs", "--stdout"],
}
NOT_EMBEDDED = {  # generated and checked, but only linked from the docs
    "results/tsp100_collapse/paper_size/ablations.md",  # 219 lines of per-5-batch rows
    "results/large_n/table.md",  # 75 lines: the docs hold its gaps against n (gaps.md) and link the rest
}
BLOCK = re.compile(r"^<!-- BEGIN (\S+) -->\n(.*?)^<!-- END -->$", flags=re.S | re.M)  # whole lines, not `quoted`
# run as `python <script>` (or `python -m <module>`) is, from the repository root, but as if matplotlib
# were not installed: the scripts' optional figures are then not redrawn over the committed ones
WITHOUT_MATPLOTLIB = """
import os, runpy, sys
sys.modules['matplotlib'] = None
if sys.argv[1] == '-m':
    sys.argv, sys.path[0] = sys.argv[2:], os.getcwd()
    runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)
else:
    sys.argv = sys.argv[1:]
    sys.path[0] = os.path.dirname(os.path.abspath(sys.argv[0]))
    runpy.run_path(sys.argv[0], run_name='__main__')
"""


def difference(name, expected, actual):
    """None where the two texts are equal byte for byte, else one line naming the first line that differs."""
    if expected == actual:
        return None
    old, new = expected.splitlines(keepends=True), actual.splitlines(keepends=True)
    i = next((i for i, (a, b) in enumerate(zip(old, new)) if a != b), min(len(old), len(new)))
    return f"{name}, line {i + 1}: {old[i] if i < len(old) else '(end)'!r} != {new[i] if i < len(new) else '(end)'!r}"


def block_problems(doc, text):
    """Each generated block of a doc's text whose file is missing, is not a generated table, or differs."""
    problems = []
    if len(re.findall(r"^<!-- BEGIN ", text, flags=re.M)) != len(BLOCK.findall(text)):
        problems.append(f"{doc}: a <!-- BEGIN ... --> without its <!-- END -->")
    for path, content in BLOCK.findall(text):
        if path not in GENERATED:
            problems.append(f"{doc}: {path} is not in GENERATED (no command regenerates it)")
        elif not os.path.exists(os.path.join(ROOT, path)):
            problems.append(f"{doc}: {path} does not exist")
        else:
            problems.append(difference(f"{doc}: the block of {path} against the file", read(path), content))
    return [p for p in problems if p]


def test_the_docs_hold_each_generated_table_exactly():
    embedded = set()
    for doc in DOCS:
        text = read(doc)
        assert not block_problems(doc, text), "\n".join(block_problems(doc, text))
        embedded.update(path for path, _ in BLOCK.findall(text))
    assert embedded == set(GENERATED) - NOT_EMBEDDED


@pytest.mark.parametrize("table", sorted(GENERATED))
def test_each_generated_table_regenerates_from_the_committed_data(table):
    argv = [sys.executable, "-c", WITHOUT_MATPLOTLIB, *GENERATED[table]]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONIOENCODING": "utf-8"}  # the tables hold ±
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, encoding="utf-8", env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    problem = difference(f"{table} against `python {' '.join(GENERATED[table])}`", read(table), proc.stdout)
    assert problem is None, f"{problem}\nregenerate: python {' '.join(GENERATED[table])} > {table}"


def test_a_changed_digit_is_caught():
    doc = next(doc for doc in DOCS if BLOCK.search(read(doc)))
    text = read(doc)
    match = BLOCK.search(text)
    digit = match.start(2) + re.search(r"\d", match[2]).start()  # the block's first digit
    changed = text[:digit] + str((int(text[digit]) + 1) % 10) + text[digit + 1 :]
    assert block_problems(doc, text) == []
    assert [f"the block of {match[1]} against the file" in p for p in block_problems(doc, changed)] == [True]
    unclosed = text[: match.end()].replace("<!-- END -->", "") + text[match.end() :]
    assert any("without its <!-- END -->" in p for p in block_problems(doc, unclosed))
    # the check of a regenerated table: the committed file with one digit changed
    table = read(match[1])
    digit = re.search(r"\d", table).start()
    changed = table[:digit] + str((int(table[digit]) + 1) % 10) + table[digit + 1 :]
    assert difference(match[1], table, table) is None
    assert difference(match[1], table, changed).startswith(f"{match[1]}, line {table[:digit].count(chr(10)) + 1}: ")
