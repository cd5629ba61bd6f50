"""The PromQL the project ships (deploy/prometheus-rules.yaml, the queries of docs/operations.md) as Prometheus would take it:
every expression parses, and every series, label and label value it selects is one the service exports, so no
rule waits forever on a misspelt name. And `planner_ready`, the readiness the first rule watches, follows the
service's status."""

import re
from pathlib import Path

import httpx
import promql_parser
import yaml

from planner_service.server.app import Runtime
from planner_service.server.metrics import ABORT_STAGES, DEADLINE_STAGES, FAILURE_REASONS, STAGES
from planner_service.server.settings import Settings
from test_metrics import FAMILIES, families, value

ROOT = Path(__file__).resolve().parent.parent
RULES = ROOT / "deploy" / "prometheus-rules.yaml"
TARGET_LABELS = {"instance", "job", "replica"}  # added by the scrape (and by the Ray metrics merge)
SUFFIXES = ("_total", "_bucket", "_count", "_sum")


def readme_queries() -> list[str]:
    block = (ROOT / "docs" / "operations.md").read_text().split("```promql\n", 1)[1].split("```", 1)[0]
    queries: list[str] = []
    for line in block.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        if line[0].isspace():
            queries[-1] += " " + line.strip()  # a continuation of the query above
        else:
            queries.append(line)
    return queries


def selectors(node):
    """Every VectorSelector under a parsed expression."""
    if isinstance(node, promql_parser.VectorSelector):
        yield node
        return
    for attr in ("lhs", "rhs", "expr", "vector_selector", "param"):
        child = getattr(node, attr, None)
        if child is not None:
            yield from selectors(child)
    for arg in getattr(node, "args", None) or ():
        yield from selectors(arg)


def family_of(sample: str) -> tuple[str, set[str]]:
    for name in (sample, *(sample.removesuffix(s) for s in SUFFIXES if sample.endswith(s))):
        if name in FAMILIES:
            kind, labels = FAMILIES[name]
            return name, labels | ({"le"} if sample.endswith("_bucket") else set())
    raise AssertionError(f"{sample}: not a series the service exports")


def test_every_rule_is_complete_and_every_expression_parses():
    rules = [r for g in yaml.safe_load(RULES.read_text())["groups"] for r in g["rules"]]
    assert len({r["alert"] for r in rules}) == len(rules) >= 6
    for rule in rules:
        assert rule["labels"]["severity"] in ("warning", "critical") and rule["annotations"]["summary"], rule
        assert re.fullmatch(r"\d+[smh]", rule.get("for", "0s")), rule
        promql_parser.parse(rule["expr"])
    assert len(readme_queries()) == 2
    for query in readme_queries():
        promql_parser.parse(query)


def test_every_selected_series_label_and_value_is_exported(served):
    httpx.post(served.url + "/v1/plan", content=b"{", headers={"content-type": "application/json"})  # labelled children
    httpx.get(served.url + "/metrics")
    exported = {s.name for fam in families(served).values() for s in fam.samples}
    routes = set(served.app.openapi()["paths"])  # every route template (the handler label's values)
    known = {"reason": set(FAILURE_REASONS), "stage": {*DEADLINE_STAGES, *ABORT_STAGES, *STAGES}, "handler": routes}
    rules = [r["expr"] for g in yaml.safe_load(RULES.read_text())["groups"] for r in g["rules"]]
    checked = 0
    for expr in rules + readme_queries():
        for sel in selectors(promql_parser.parse(expr)):
            _, labels = family_of(sel.name)
            assert sel.name in exported, (sel.name, expr)
            for m in sel.matchers.matchers:
                assert m.name in labels | TARGET_LABELS, (sel.name, m.name, expr)
                if m.name in known and m.op in (promql_parser.MatchOp.Equal, promql_parser.MatchOp.Re):
                    # each alternative of the (anchored) value matches some exported value: a typo never counts
                    for alt in m.value.split("|") if m.op == promql_parser.MatchOp.Re else [re.escape(m.value)]:
                        assert any(re.fullmatch(alt, v) for v in known[m.name]), (m.name, alt, expr)
                checked += 1
    assert checked >= 8


def test_planner_ready_is_1_only_while_the_readiness_probe_answers_200(served, ckpt):
    assert httpx.get(served.url + "/v2/health/ready").status_code == 200
    assert value(families(served), "planner_ready", "planner_ready") == 1
    rt = Runtime(Settings(checkpoint=ckpt, warmup_iters=0))
    try:
        read = lambda: [s.value for f in rt.metrics.registry.collect() for s in f.samples if s.name == "planner_ready"]  # noqa: E731
        assert read() == [0.0]  # loading
        rt.load()
        assert rt.status == "ready" and read() == [1.0]
        rt.begin_drain()
        assert read() == [0.0]
    finally:
        rt.shutdown()
