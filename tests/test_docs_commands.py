"""Every pipeline command README.md and docs/*.md show works as written, as far as the config can
tell: it composes (a key or group option that does not exist fails, naming the file, the line
and the command), each job of a `-m` sweep included, its values pass `pipeline/settings.py`, and
the stages it would run accept it (`check_config`: e.g. a fine-tune phase on a dataset the run
does not decode, a tap beyond the schedule). Paths are placeholders: nothing is read or run, and
the checks of what they point at (`input_problems`: dataset roots and their layouts) are left out.

Also: every relative link of those documents names a file of this repository (and a heading
of it where the link has an anchor), so the documentation stands alone.
"""

from __future__ import annotations

import itertools
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SHELL_FENCES = {"", "bash", "sh", "shell", "console"}
PREFIX = "python -m pipeline"


@dataclass(frozen=True)
class Command:
    file: str
    line: int
    text: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.text}"


def _commands_in_line(text: str) -> list[str]:
    """`python -m pipeline …` commands on one (joined) shell line: a `$ ` prompt and a trailing
    `# comment` dropped, several commands joined by `&&` or `;` split."""
    text = text.strip().removeprefix("$ ")
    found = []
    for part in re.split(r"\s*(?:&&|;)\s*", text):
        part = re.sub(r"\s+#.*$", "", part).strip()
        if part.startswith(PREFIX):
            found.append(part)
    return found


def extract_commands(path: Path) -> list[Command]:
    """Every pipeline command of a Markdown file: in shell fences (backslash continuations joined)
    and in inline code spans."""
    name = str(path.relative_to(REPO))
    found: list[Command] = []
    fence: str | None = None
    pending, start = "", 0
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith("```"):
            fence = stripped[3:].strip() if fence is None else None
            pending = ""
            continue
        if fence is not None:
            if fence not in SHELL_FENCES:
                continue
            if not pending:
                start = number
            if stripped.endswith("\\"):
                pending += stripped[:-1] + " "
                continue
            found += [Command(name, start, c) for c in _commands_in_line(pending + stripped)]
            pending = ""
            continue
        for span in re.findall(r"`([^`]+)`", line):
            found += [Command(name, number, c) for c in _commands_in_line(span)]
    return found


ALL_COMMANDS = [c for doc in DOCS for c in extract_commands(doc)]


def jobs_of(command: Command) -> tuple[str, list[tuple[list[str], dict]]]:
    """(sub-command, its jobs): one job, or one per combination of a `-m` sweep. A job is the
    overrides to compose and the values to set on the result: a sweep over plain keys (not config
    groups) composes once and sets each job's values, as Hydra's override of a plain key would."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from pipeline.cli import flags_first

    tokens = shlex.split(command.text)[len(PREFIX.split()) :]
    assert tokens and tokens[0] in ("run", "status", "report"), f"{command}: not `run`, `status` or `report`"
    args = flags_first(tokens[1:])
    flags = [a for a in args if a.startswith("-")]
    overrides = [a for a in args if not a.startswith("-") and a not in ("job", "hydra", "all")]
    if "-m" not in flags and "--multirun" not in flags:
        return tokens[0], [(overrides, {})]
    parsed = OverridesParser.create().parse_overrides(overrides)
    swept = [o for o in parsed if o.is_sweep_override()]
    if all("." in o.get_key_element() and not o.get_key_element().startswith(("+", "~")) for o in swept):
        fixed = [o.input_line for o in parsed if not o.is_sweep_override()]
        first = [f"{o.get_key_element()}={next(iter(o.sweep_string_iterator()))}" for o in swept]
        keys = [o.get_key_element() for o in swept]
        values = itertools.product(*(list(o.sweep_iterator()) for o in swept))
        return tokens[0], [([*fixed, *first], dict(zip(keys, job))) for job in values]
    choices = [
        [f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()] if o.is_sweep_override() else [o.input_line]
        for o in parsed
    ]
    return tokens[0], [(list(job), {}) for job in itertools.product(*choices)]


def test_the_docs_show_commands():
    files = {c.file for c in ALL_COMMANDS}
    assert {"README.md", "docs/running.md", "docs/sweeps.md", "docs/infer.md"} <= files, files
    readme = [c.text for c in ALL_COMMANDS if c.file == "README.md"]
    assert any("dataset=arctic" in c and "extract.num_gpus=1" in c for c in readme)  # the real run, GPUs on
    assert any("stage=infer" in c and "runs/synthetic/model/L15_s7" in c for c in readme)


@pytest.fixture(scope="module")
def compose():
    """The plain config a CLI job gets for these overrides, with `updates` set as plain-key
    overrides: Hydra's config tree initialised once for the module (pipeline/config.py's
    `load_config` initialises it per call) and each distinct override list composed once."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    from pipeline.config import CONF_DIR
    from pipeline.paths import absolute_paths

    composed: dict[tuple, object] = {}

    def plain(overrides: list[str], updates: dict) -> dict:
        key = tuple(overrides)
        if key not in composed:
            composed[key] = hydra_compose(config_name="config", overrides=overrides)
        cfg = composed[key].copy()
        for dotted, value in updates.items():
            OmegaConf.update(cfg, dotted, value, merge=False)
        return absolute_paths(OmegaConf.to_container(cfg, resolve=True))

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        yield plain


@pytest.mark.parametrize("command", ALL_COMMANDS, ids=[f"{c.file}:{c.line}" for c in ALL_COMMANDS])
def test_documented_command_composes_and_is_accepted(command, compose, tmp_path):
    import stages  # noqa: F401 — registers the stages
    from pipeline.context import RunContext
    from pipeline.settings import problems
    from pipeline.stage import REGISTRY, PipelineError, check_config, dag_order, get_stage

    sub, jobs = jobs_of(command)
    for overrides, updates in jobs:
        job = " ".join(
            [o for o in overrides if o.split("=")[0] not in updates] + [f"{k}={v}" for k, v in updates.items()]
        )
        try:
            cfg = compose(overrides, updates)
        except Exception as exc:  # Hydra's errors name the override; say which command it came from
            pytest.fail(f"{command}\n  does not compose ({job}):\n  {type(exc).__name__}: {exc}")
        # Artifacts are looked up (never written) under a root of the test's own, not the checkout's runs/.
        cfg = absolute_paths_under(cfg, tmp_path / "run")
        found = problems(cfg)
        assert not found, f"{command}\n  invalid values: {found}"
        if sub != "run":
            continue
        ctx = RunContext(cfg)
        name = str(cfg.get("stage", "all"))
        try:
            if name == "all":
                check_config(
                    [s for s in dag_order() if all(u in REGISTRY for u in s.upstream_for(ctx))], ctx, inputs=False
                )
            else:
                check_config([get_stage(name)], ctx, inputs=False)
        except PipelineError as exc:
            pytest.fail(f"{command}\n  is refused ({job}):\n  {exc}")
    assert not (tmp_path / "run").exists(), f"{command}: checking it wrote {tmp_path / 'run'}"


def absolute_paths_under(cfg: dict, root: Path) -> dict:
    """`cfg` with `paths.root` moved to `root` (the stages' checks read artifact metadata there)."""
    return {**cfg, "paths": {**cfg["paths"], "root": str(root)}}


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = heading.strip().lstrip("#").strip().replace("`", "").lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    inside, found = False, set()
    for line in path.read_text().splitlines():
        if line.strip().startswith("```"):
            inside = not inside
        elif not inside and line.startswith("#"):
            found.add(_slug(line))
    return found


def test_every_relative_link_names_a_file_of_the_repository():
    bad = []
    for doc in DOCS:
        text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue  # a web address: not a path
            path_part, _, anchor = target.partition("#")
            path = (doc.parent / path_part).resolve() if path_part else doc
            where = f"{doc.relative_to(REPO)}: ({target})"
            if REPO not in path.parents and path != REPO:
                bad.append(f"{where} points outside the repository")
            elif not path.exists():
                bad.append(f"{where}: no such file")
            elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
                bad.append(f"{where}: no heading #{anchor} in {path.relative_to(REPO)}")
    assert not bad, "\n".join(bad)
