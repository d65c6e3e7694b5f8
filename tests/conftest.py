"""pytest hooks shared by the tests: the fuzz suite's count of malformed inputs, reported at the end."""


def pytest_terminal_summary(terminalreporter):
    """Sums the ``fuzz_cases`` property that tests/test_fuzz.py records for each of its tables."""
    n, seconds, failed = 0, 0.0, 0
    for outcome in ("passed", "failed"):
        for report in terminalreporter.stats.get(outcome, []):
            cases = dict(getattr(report, "user_properties", ())).get("fuzz_cases")
            if cases is not None and getattr(report, "when", "call") == "call":
                n += cases
                seconds += report.duration
                failed += outcome == "failed"
    if n:
        terminalreporter.write_line(f"fuzz: {n} malformed inputs tried in {seconds:.1f} s "
                                    f"({failed} tables failed)")
