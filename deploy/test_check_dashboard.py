"""Tests of deploy/check_dashboard.py (standard library only):
python3 -m unittest discover -s deploy -p 'test_*.py'"""

import contextlib
import io
import json
import os
import sys
import tempfile
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import check_dashboard as cd  # noqa: E402

METRICS_TEXT = """\
# HELP pmg_requests_total Generation requests by protocol and outcome
# TYPE pmg_requests_total counter
pmg_requests_total{outcome="ok",protocol="http"} 3
# HELP pmg_batch_size Jobs per denoiser call
# TYPE pmg_batch_size histogram
pmg_batch_size_bucket{le="1"} 2
pmg_batch_size_bucket{le="+Inf"} 2
pmg_batch_size_sum 2
pmg_batch_size_count 2
# TYPE pmg_queue_depth gauge
pmg_queue_depth 0
"""


def run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cd.main(argv)
    return code, out.getvalue() + err.getvalue()


class PromqlTest(unittest.TestCase):
    def refs(self, expr):
        return sorted((r.metric, tuple(sorted(r.labels))) for r in cd.parse_promql(expr).refs)

    def test_functions_keywords_numbers_and_ranges_are_not_metrics(self):
        expr = 'histogram_quantile(0.95, sum by (le, stage) (rate(a_bucket{job="pmg", x=~"$v"}[$__rate_interval] offset 5m))) > 1e3'
        self.assertEqual(self.refs(expr), [("a_bucket", ("job", "x"))])
        self.assertEqual(cd.parse_promql(expr).grouping, {"le", "stage"})

    def test_binary_operators_and_vector_matching(self):
        expr = "a / on(instance) group_left(version) b and c unless d or vector(0)"
        self.assertEqual([r[0] for r in self.refs(expr)], ["a", "b", "c", "d"])
        self.assertEqual(cd.parse_promql(expr).grouping, {"instance", "version"})

    def test_name_matcher_and_subquery(self):
        self.assertEqual(self.refs('max_over_time({__name__="q", le="1"}[10m:1m])'), [("q", ("le",))])
        self.assertTrue(cd.parse_promql('{__name__=~"q.*"}').problems)

    def test_strings_do_not_leak_names(self):
        self.assertEqual(self.refs('label_replace(a, "dst", "$1", "src", "(not_a_metric)")'), [("a", ())])

    def test_grafana_variable_queries(self):
        self.assertEqual(cd.parse_grafana_variable_query('label_values(m{job="pmg"}, instance)'), ['m{job="pmg"}'])
        self.assertEqual(cd.parse_grafana_variable_query("label_values(instance)"), [])
        self.assertEqual(cd.parse_grafana_variable_query("query_result(sum(m))"), ["sum(m)"])


class SourcesTest(unittest.TestCase):
    def test_metrics_rs_of_the_server(self):
        known = cd.known_from_metrics_rs(cd.DEFAULT_METRICS_RS)
        self.assertEqual(known.labels["pmg_requests_total"], {"protocol", "outcome"})
        self.assertEqual(known.labels["pmg_stage_duration_seconds_bucket"], {"stage", "le"})
        self.assertIn("pmg_cancelled_jobs_total", known.labels)
        self.assertEqual(known.families.get("pmg_batch_size"), "histogram")
        self.assertNotIn("pmg_batch_size", known.labels)

    def test_metrics_text(self):
        known = cd.known_from_metrics_text(METRICS_TEXT, "text")
        self.assertEqual(known.labels["pmg_requests_total"], {"outcome", "protocol"})
        self.assertEqual(known.labels["pmg_batch_size_bucket"], {"le"})
        self.assertIn("pmg_batch_size", known.families)

    def test_rule_file_scalars(self):
        with tempfile.NamedTemporaryFile("w", suffix=".yml", delete=False) as f:
            f.write(
                "groups:\n"
                "  - name: g\n"
                "    rules:\n"
                "      - record: job:a:rate5m\n"
                "        expr: sum(rate(a[5m]))  # comment\n"
                "      - alert: Block\n"
                "        expr: |\n"
                "          b\n"
                "            > 1\n"
                "        for: 1m\n"
                "      - expr: 'c{x=\"1\"} > 0'\n"
                "        alert: Quoted\n"
            )
        try:
            queries, recorded = cd.rule_queries(f.name)
        finally:
            os.unlink(f.name)
        self.assertEqual([q for _, q in queries], ["sum(rate(a[5m]))", "b\n> 1", 'c{x="1"} > 0'])
        self.assertEqual(recorded, {"job:a:rate5m"})


class CheckTest(unittest.TestCase):
    def setUp(self):
        self.dir = tempfile.mkdtemp()
        self.metrics = os.path.join(self.dir, "metrics.txt")
        with open(self.metrics, "w") as f:
            f.write(METRICS_TEXT)

    def tearDown(self):
        for name in os.listdir(self.dir):
            os.unlink(os.path.join(self.dir, name))
        os.rmdir(self.dir)

    def files(self, exprs, rule="up == 0"):
        dash = os.path.join(self.dir, "d.json")
        with open(dash, "w") as f:
            json.dump({"panels": [{"title": "p", "targets": [{"refId": "A", "expr": e} for e in exprs]}]}, f)
        rules = os.path.join(self.dir, "r.yml")
        with open(rules, "w") as f:
            f.write(f"groups:\n  - name: g\n    rules:\n      - alert: A\n        expr: {rule}\n")
        return ["--dashboard", dash, "--rules", rules]

    def test_the_repository_files_pass_against_metrics_rs(self):
        code, out = run([])
        self.assertEqual(code, 0, out)

    def test_known_metrics_pass(self):
        code, out = run(["--metrics", self.metrics] + self.files(
            ['sum by (outcome) (rate(pmg_requests_total{protocol="http"}[5m]))',
             "histogram_quantile(0.9, sum by (le) (rate(pmg_batch_size_bucket[5m])))"]))
        self.assertEqual(code, 0, out)

    def test_unknown_metric_fails(self):
        code, out = run(["--metrics", self.metrics] + self.files(["rate(pmg_typo_total[5m])"]))
        self.assertEqual(code, 1)
        self.assertIn("unknown metric pmg_typo_total", out)

    def test_metric_missing_from_the_scrape_fails(self):
        code, out = run(["--metrics", self.metrics] + self.files(["pmg_in_flight_requests"]))
        self.assertEqual(code, 1)
        self.assertIn("unknown metric pmg_in_flight_requests", out)

    def test_bare_histogram_name_fails(self):
        code, out = run(["--metrics", self.metrics] + self.files(["pmg_batch_size"]))
        self.assertEqual(code, 1)
        self.assertIn("pmg_batch_size is a histogram", out)

    def test_unknown_label_fails(self):
        code, out = run(["--metrics", self.metrics] + self.files(['pmg_requests_total{reason="x"}']))
        self.assertEqual(code, 1)
        self.assertIn("has no label reason", out)

    def test_unknown_grouping_label_fails(self):
        code, out = run(["--metrics", self.metrics] + self.files(["sum by (reason) (pmg_requests_total)"]))
        self.assertEqual(code, 1)
        self.assertIn("unknown label reason", out)

    def test_rules_are_checked_too(self):
        code, out = run(["--metrics", self.metrics] + self.files(["pmg_queue_depth"], rule="pmg_nope > 1"))
        self.assertEqual(code, 1)
        self.assertIn("alert A: unknown metric pmg_nope", out)


if __name__ == "__main__":
    unittest.main()
