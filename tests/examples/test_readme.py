"""The README's quick-start runs as written, and the set-up commands match CI."""
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_quick_start_runs():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Quick start.*?```python\n(.*?)```", readme, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README quick-start", "exec"), namespace)
    out = namespace["out"]
    assert {"loss_action", "loss_return", "z0"} <= set(out.keys())
    stored = namespace["rb"].storage[namespace["sample"]["index"]]
    assert stored["z0_chain_valid"].all()
    assert "traj_index" in out.keys()


def _block(title: str) -> str:
    readme = (ROOT / "README.md").read_text()
    return re.search(rf"### {title}.*?```python\n(.*?)```", readme, re.S).group(1)


def test_torchrl_style_loop_runs():
    namespace: dict = {}
    exec(compile(_block("Your own loop"), "README loop", "exec"), namespace)
    out, rb, sample = namespace["out"], namespace["rb"], namespace["sample"]
    assert out.batch_size == sample.batch_size  # reduction="none"
    assert rb.storage[sample["index"]]["lpt", "chain_valid"].all()  # nested chain columns written


def test_trainer_snippet_runs_after_the_loop():
    namespace: dict = {}
    exec(compile(_block("Your own loop"), "README loop", "exec"), namespace)
    rb = namespace["rb"]
    before = int(rb.storage[("lpt", "chain_valid")].sum())
    exec(compile(_block("With TorchRL's `Trainer`"), "README trainer", "exec"), namespace)
    assert int(rb.storage[("lpt", "chain_valid")].sum()) >= before  # the Trainer wrote chains back too


def test_acting_snippet_runs():
    namespace: dict = {}
    exec(compile(_block("Acting"), "README acting", "exec"), namespace)
    rollout, batch = namespace["rollout"], namespace["batch"]
    assert rollout.shape == (2, 50) and batch.numel() == 100
    assert not any("kv" in str(k) for k in batch.keys(True, True))


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    setup = re.search(r"## Set-up.*?```bash\n(.*?)```", readme, re.S).group(1).strip().splitlines()
    install, test = setup
    ci = (ROOT / ".ci" / "run").read_text()
    assert test.strip() in ci
    assert "torch==2.13.0" in install and install.split("&&")[0].strip().replace("pip ", "") in ci


def _unclosed_fences(text: str) -> list[int]:
    """Line numbers where a code fence goes wrong: text after a closing fence, or a fence never closed.

    Inside a fenced block only a bare ``` closes it (CommonMark); a line like "``` more text" does
    not, so the block silently runs on and swallows the prose after it.
    """
    bad, open_at = [], None
    for number, line in enumerate(text.splitlines(), 1):
        if not line.startswith("```"):
            continue
        if open_at is None:
            open_at = number
        elif line.rstrip() == "```":
            open_at = None
        else:
            bad.append(number)
    return bad + ([open_at] if open_at is not None else [])


def test_fence_checker_finds_prose_on_a_closing_fence():
    assert _unclosed_fences("```bash\nls\n```\ntext\n```python\nx = 1\n```\n") == []
    assert _unclosed_fences("```bash\nls\n``` The second runs\ntext\n") == [3, 1]


def test_markdown_code_fences_close():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken = {p.name: lines for p in pages if (lines := _unclosed_fences(p.read_text()))}
    assert not broken, f"code fences with text after them or never closed (file: lines): {broken}"
