#!/usr/bin/env python3
"""Checks that the Grafana dashboard and the Prometheus alert rules use only
metrics (and labels) the pmg service exports.

Every PromQL expression is taken from the dashboard JSON (panel targets and
template-variable queries) and from the alert rules (``expr:``). Each metric
name it selects must be known, and so must each label it matches on or groups
by. The known metrics come from a Prometheus text exposition when one is
given (``--metrics FILE`` or ``--metrics http://host:port/metrics``: exactly
the series a running server exported), else from ``server/src/metrics.rs``
(every metric the code registers; a histogram ``foo`` stands for the series
``foo_bucket``, ``foo_sum`` and ``foo_count``).

Prometheus adds ``up`` (and the other ``scrape_*`` series) for every target,
and ``job``/``instance`` (and, where relabelling adds them, ``namespace``,
``pod``) to every series; those are always known. Names made by recording
rules in the rule files are known too.

Standard library only. Exit status 0 when everything is known, 1 when
something is not, 2 on a usage or parse error.

    python3 deploy/check_dashboard.py                       # against metrics.rs
    python3 deploy/check_dashboard.py --metrics metrics.txt # against a scrape
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys
import urllib.request
from dataclasses import dataclass, field

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_METRICS_RS = os.path.join(ROOT, "server", "src", "metrics.rs")
DEFAULT_DASHBOARDS = os.path.join(ROOT, "deploy", "grafana", "dashboards", "*.json")
DEFAULT_RULES = os.path.join(ROOT, "deploy", "prometheus", "alerts.yml")

# Labels Prometheus attaches to every scraped series (target labels), including
# the ones deploy/k8s/podmonitor.yaml and prometheus.yml add by relabelling.
TARGET_LABELS = frozenset({"job", "instance", "namespace", "pod", "deployment", "service", "container"})
# Series Prometheus itself records for every scrape target, and its alert series.
PROMETHEUS_SERIES = frozenset({
    "up",
    "scrape_duration_seconds",
    "scrape_samples_scraped",
    "scrape_samples_post_metric_relabeling",
    "scrape_series_added",
    "ALERTS",
    "ALERTS_FOR_STATE",
})
PROMETHEUS_SERIES_LABELS = {"ALERTS": {"alertname", "alertstate", "severity"},
                            "ALERTS_FOR_STATE": {"alertname", "severity"}}

# PromQL words that are neither metrics nor functions (functions and
# aggregations are recognised by the "(" that follows them).
KEYWORDS = frozenset({
    "by", "without", "on", "ignoring", "group_left", "group_right", "offset",
    "bool", "and", "or", "unless", "inf", "nan", "start", "end", "atan2",
})
GROUPING = re.compile(r"\b(by|without|on|ignoring|group_left|group_right)\s*\(([^()]*)\)")
STRING = re.compile(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'|`[^`]*`')
NAME_MATCHER = re.compile(r'__name__\s*(=~|!~|!=|=)\s*("(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\')')
SELECTOR = re.compile(r"(?<![\w:.])([A-Za-z_:][\w:]*)?\s*\{([^{}]*)\}")
MATCHER_LABEL = re.compile(r"([A-Za-z_][\w]*)\s*(?:=~|!~|!=|=)")
IDENT = re.compile(r"(?<![\w:.$])([A-Za-z_:][\w:]*)")
GRAFANA_VAR = re.compile(r"\$\{[^}]*\}|\$[A-Za-z_]\w*|\[\[[^\]]*\]\]")
RANGE = re.compile(r"\[[^\[\]]*\]")


class CheckError(Exception):
    """A file that cannot be read or parsed (exit status 2)."""


@dataclass
class Known:
    """Series names with the label names each carries."""

    labels: dict[str, set[str]] = field(default_factory=dict)
    # Histogram (and summary) family names: not a series by themselves.
    families: dict[str, str] = field(default_factory=dict)
    source: str = ""

    def add(self, name: str, labels: set[str]) -> None:
        self.labels.setdefault(name, set()).update(labels)


@dataclass
class Reference:
    metric: str
    labels: set[str]


@dataclass
class Parsed:
    refs: list[Reference]
    grouping: set[str]
    problems: list[str]


# ---------------------------------------------------------------- PromQL ---

def _unquote(literal: str) -> str:
    body = literal[1:-1]
    if literal[0] == "`":
        return body
    return re.sub(r"\\(.)", r"\1", body)


def parse_promql(expr: str) -> Parsed:
    """The metric names an expression selects, the labels it matches on per
    selector, and the labels it groups or matches by. Not a full PromQL
    parser: enough for selectors, functions, aggregations, binary operators,
    ranges, subqueries, offsets and Grafana variables."""
    refs: list[Reference] = []
    grouping: set[str] = set()
    problems: list[str] = []
    s = re.sub(r"#[^\n]*", "", expr)  # comments

    # Metric names given as __name__ matchers, before strings are blanked.
    by_name: list[str | None] = []
    for m in NAME_MATCHER.finditer(s):
        op, value = m.group(1), _unquote(m.group(2))
        if op == "=":
            by_name.append(value)
        else:
            by_name.append(None)
            problems.append(f"__name__{op}{m.group(2)} selects metrics by pattern; cannot be checked")
    s = STRING.sub('""', s)
    s = RANGE.sub(" ", s)  # ranges, subqueries, and Grafana's [[var]]
    s = GRAFANA_VAR.sub("0", s)  # $__rate_interval, ${var}, $var outside strings

    bare_index = 0

    def selector(m: re.Match) -> str:
        nonlocal bare_index
        name, body = m.group(1), m.group(2)
        labels = {lab for lab in MATCHER_LABEL.findall(body) if lab != "__name__"}
        if name and name.lower() not in KEYWORDS:
            refs.append(Reference(name, labels))
            return " "
        # A bare {…} selector: its name is a __name__ matcher, if any.
        if "__name__" in body and bare_index < len(by_name):
            metric = by_name[bare_index]
            bare_index += 1
            if metric:
                refs.append(Reference(metric, labels))
        else:
            problems.append("a selector without a metric name cannot be checked")
        return (" " + name + " ") if name else " "

    s = SELECTOR.sub(selector, s)

    def group(m: re.Match) -> str:
        grouping.update(x.strip() for x in m.group(2).split(",") if x.strip())
        return " "

    s = GROUPING.sub(group, s)
    for m in IDENT.finditer(s):
        word = m.group(1)
        rest = s[m.end():].lstrip()
        if rest.startswith("("):
            continue  # a function or an aggregation
        if word.lower() in KEYWORDS:
            continue
        refs.append(Reference(word, set()))
    return Parsed(refs, grouping, problems)


def parse_grafana_variable_query(query: str) -> list[str]:
    """The PromQL inside a Grafana Prometheus variable query."""
    q = query.strip()
    m = re.fullmatch(r"label_values\((.*),\s*([A-Za-z_]\w*)\s*\)", q, re.S)
    if m:
        return [m.group(1)]
    if re.fullmatch(r"label_values\(\s*[A-Za-z_]\w*\s*\)", q):
        return []  # label values over all series: no metric named
    m = re.fullmatch(r"query_result\((.*)\)", q, re.S)
    if m:
        return [m.group(1)]
    if re.match(r"(metrics|label_names)\(", q):
        return []
    return [q]


# ---------------------------------------------------- sources of queries ---

def dashboard_queries(path: str) -> list[tuple[str, str]]:
    """(where, PromQL) for every panel target and variable query."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, ValueError) as e:
        raise CheckError(f"{path}: {e}") from e
    out: list[tuple[str, str]] = []

    def panels(items, trail):
        for p in items or []:
            title = p.get("title", f"id {p.get('id')}")
            for t in p.get("targets", []) or []:
                if isinstance(t.get("expr"), str) and t["expr"].strip():
                    out.append((f"{path}: panel '{title}' target {t.get('refId', '?')}", t["expr"]))
            panels(p.get("panels"), trail + [title])

    panels(doc.get("panels"), [])
    for var in (doc.get("templating") or {}).get("list", []) or []:
        if var.get("type") != "query":
            continue
        query = var.get("query")
        if isinstance(query, dict):
            query = query.get("query", "")
        for expr in parse_grafana_variable_query(query or ""):
            out.append((f"{path}: variable '{var.get('name')}'", expr))
    return out


def rule_queries(path: str) -> tuple[list[tuple[str, str]], set[str]]:
    """(where, PromQL) for every `expr:` of a rule file, and the names its
    recording rules define. A small line-based reader of the YAML subset rule
    files use (plain, quoted and block scalars), so no YAML library is needed."""
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except OSError as e:
        raise CheckError(f"{path}: {e}") from e
    out: list[tuple[str, str]] = []
    recorded: set[str] = set()
    current = "?"
    key_re = re.compile(r"^(\s*)(?:-\s+)?(alert|record|expr):\s*(.*)$")
    i = 0
    while i < len(lines):
        m = key_re.match(lines[i])
        i += 1
        if not m:
            continue
        key, value = m.group(2), m.group(3).strip()
        # The column of the key itself ("- expr:" puts it two past the dash);
        # a block scalar's lines are indented further than that.
        key_indent = lines[i - 1].index(key + ":")
        if value[:1] in ("|", ">"):
            block = []
            while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > key_indent):
                block.append(lines[i].strip())
                i += 1
            value = "\n".join(block).strip()
        elif value[:1] in ('"', "'"):
            quote = value[0]
            end = value.rfind(quote)
            if end <= 0:
                raise CheckError(f"{path}:{i}: unterminated quoted {key}")
            raw = value[1:end]
            value = raw.replace("''", "'") if quote == "'" else re.sub(r"\\(.)", r"\1", raw)
        else:
            value = re.sub(r"\s+#.*$", "", value)
        if key == "alert":
            current = f"alert {value}"
        elif key == "record":
            current = f"record {value}"
            recorded.add(value)
        else:
            out.append((f"{path}: {current}", value))
    if not out:
        raise CheckError(f"{path}: no expr found")
    return out, recorded


# ------------------------------------------------------- known metrics ---

def known_from_metrics_text(text: str, source: str) -> Known:
    known = Known(source=source)
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            parts = line.split()
            if len(parts) >= 4 and parts[1] == "TYPE" and parts[3] in ("histogram", "summary"):
                known.families[parts[2]] = parts[3]
            continue
        m = re.match(r"([A-Za-z_:][\w:]*)\s*(\{(.*)\})?\s", line + " ")
        if not m:
            raise CheckError(f"{source}: cannot read the line {line!r}")
        labels = set(re.findall(r'([A-Za-z_]\w*)\s*=\s*"', m.group(3) or ""))
        known.add(m.group(1), labels)
    if not known.labels:
        raise CheckError(f"{source}: no samples in the metrics text")
    return known


_CONSTRUCTOR = re.compile(
    r"\b(IntCounterVec|IntCounter|CounterVec|Counter|IntGaugeVec|IntGauge|GaugeVec|Gauge|HistogramVec|Histogram)"
    r"::(?:new|with_opts)\s*\("
)
_NAME = re.compile(r'(?:\b(?:Opts|HistogramOpts)::new|\b(?:IntCounter|Counter|IntGauge|Gauge)::new)\s*\(\s*"([^"]+)"')


def known_from_metrics_rs(path: str) -> Known:
    """Every metric the Rust code constructs with the `prometheus` crate:
    `XVec::new(Opts::new("name", ..), &["label", ..])`, `X::with_opts(..)`,
    `IntGauge::new("name", ..)`."""
    try:
        with open(path, encoding="utf-8") as f:
            src = f.read()
    except OSError as e:
        raise CheckError(f"{path}: {e}") from e
    src = re.sub(r"//[^\n]*", "", src)
    known = Known(source=path)
    starts = [m for m in _CONSTRUCTOR.finditer(src)]
    for n, m in enumerate(starts):
        end = starts[n + 1].start() if n + 1 < len(starts) else len(src)
        stmt = src[m.start():end]
        stop = re.search(r"\.expect\(|\?\s*;|;", stmt)
        if stop:
            stmt = stmt[:stop.start()]
        name_m = _NAME.search(stmt)
        if not name_m:
            continue
        name = name_m.group(1)
        if re.search(r"\.(namespace|subsystem)\s*\(", stmt):
            raise CheckError(f"{path}: {name}: .namespace()/.subsystem() are not understood by this checker")
        kind = m.group(1)
        labels: set[str] = set()
        if kind.endswith("Vec"):
            lab = re.search(r"&\s*\[([^\]]*)\]\s*,?\s*\)\s*$", stmt.strip()) or re.search(r"&\s*\[([^\]]*)\]", stmt)
            if not lab:
                raise CheckError(f"{path}: {name}: cannot find the label names of this {kind}")
            labels = set(re.findall(r'"([^"]+)"', lab.group(1)))
        labels |= set(re.findall(r'\.const_label\(\s*"([^"]+)"', stmt))
        if kind.startswith("Histogram"):
            known.families[name] = "histogram"
            known.add(name + "_bucket", labels | {"le"})
            known.add(name + "_sum", labels)
            known.add(name + "_count", labels)
        else:
            known.add(name, labels)
    if not known.labels:
        raise CheckError(f"{path}: no metric definitions found")
    return known


def load_metrics_text(where: str) -> str:
    try:
        if re.match(r"https?://", where):
            with urllib.request.urlopen(where, timeout=10) as r:
                return r.read().decode("utf-8")
        with open(where, encoding="utf-8") as f:
            return f.read()
    except (OSError, ValueError) as e:
        raise CheckError(f"{where}: {e}") from e


# --------------------------------------------------------------- check ---

def check(queries: list[tuple[str, str]], known: Known, recorded: set[str]) -> tuple[list[str], set[str]]:
    """Error lines, and the set of metric names referenced."""
    errors: list[str] = []
    used: set[str] = set()
    for where, expr in queries:
        parsed = parse_promql(expr)
        errors.extend(f"{where}: {p}" for p in parsed.problems)
        if not parsed.refs:
            errors.append(f"{where}: no metric in {expr!r}")
            continue
        grouping_known = set(TARGET_LABELS)
        check_grouping = True
        for ref in parsed.refs:
            used.add(ref.metric)
            if ref.metric in known.labels:
                allowed = known.labels[ref.metric] | TARGET_LABELS
            elif ref.metric in PROMETHEUS_SERIES:
                allowed = PROMETHEUS_SERIES_LABELS.get(ref.metric, set()) | TARGET_LABELS
            elif ref.metric in recorded:
                check_grouping = False  # a recording rule's labels are not tracked
                continue
            elif ref.metric in known.families:
                errors.append(
                    f"{where}: {ref.metric} is a {known.families[ref.metric]}; select "
                    f"{ref.metric}_bucket, {ref.metric}_sum or {ref.metric}_count"
                )
                continue
            else:
                errors.append(f"{where}: unknown metric {ref.metric} (not in {known.source})")
                continue
            unknown = sorted(ref.labels - allowed)
            if unknown:
                errors.append(
                    f"{where}: {ref.metric} has no label {', '.join(unknown)} "
                    f"(it has: {', '.join(sorted(allowed))})"
                )
            grouping_known |= allowed
        unknown = sorted(parsed.grouping - grouping_known)
        if check_grouping and unknown:
            errors.append(f"{where}: groups or matches by unknown label {', '.join(unknown)}")
    return errors, used


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--metrics", help="Prometheus text exposition: a file, '-' for stdin, or an http(s) URL "
                    "(default: parse server/src/metrics.rs)")
    ap.add_argument("--metrics-rs", default=DEFAULT_METRICS_RS, help="the Rust metrics module (default: %(default)s)")
    ap.add_argument("--dashboard", action="append", help=f"dashboard JSON (repeatable; default: {DEFAULT_DASHBOARDS})")
    ap.add_argument("--rules", action="append", help=f"Prometheus rule file (repeatable; default: {DEFAULT_RULES})")
    ap.add_argument("-v", "--verbose", action="store_true", help="list every expression checked")
    args = ap.parse_args(argv)

    try:
        if args.metrics:
            text = sys.stdin.read() if args.metrics == "-" else load_metrics_text(args.metrics)
            known = known_from_metrics_text(text, args.metrics)
        else:
            known = known_from_metrics_rs(args.metrics_rs)
        dashboards = args.dashboard or sorted(glob.glob(DEFAULT_DASHBOARDS))
        rules = args.rules or [DEFAULT_RULES]
        if not dashboards:
            raise CheckError(f"no dashboard found at {DEFAULT_DASHBOARDS}")
        queries: list[tuple[str, str]] = []
        recorded: set[str] = set()
        for path in rules:
            q, r = rule_queries(path)
            queries += q
            recorded |= r
        for path in dashboards:
            queries += dashboard_queries(path)
    except CheckError as e:
        print(f"check_dashboard: {e}", file=sys.stderr)
        return 2

    errors, used = check(queries, known, recorded)
    if args.verbose:
        for where, expr in queries:
            print(f"{where}: {' '.join(expr.split())}")
    exported = set(known.labels)
    # A histogram counts as used when any of its series is.
    used_families = {f for f in known.families if any(f + s in used for s in ("_bucket", "_sum", "_count"))}
    unused = sorted(
        n for n in exported
        if n not in used and not any(n.startswith(f + "_") for f in used_families)
    )
    print(f"check_dashboard: {len(queries)} expressions, {len(used)} distinct series names, "
          f"known metrics from {known.source} ({len(exported)} series names)")
    if unused:
        print(f"check_dashboard: note: exported but not used anywhere: {', '.join(unused)}")
    for e in errors:
        print(f"ERROR {e}", file=sys.stderr)
    if errors:
        print(f"check_dashboard: FAILED, {len(errors)} problem(s)", file=sys.stderr)
        return 1
    print("check_dashboard: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
