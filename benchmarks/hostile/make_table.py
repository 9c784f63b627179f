"""Build /tmp/review/table.md from results.jsonl, applying the hand review (OVERRIDES) and fixes (FIXES)."""
import json
from collections import Counter
from pathlib import Path

REVIEW = Path("/tmp/review")
ORDER = ["CLEAR", "CORRECT", "MISLEADING", "SILENT", "CRASH", "EXECUTED"]

# id -> (expected start of desc, final class, reason). Every override is a judgement of the message text.
OVERRIDES = {
    "012": ("GDEstimator misspelt", "CLEAR", "Python's own TypeError names the missing `gamma`; clear enough"),
    "043": ("batch t contains NaN", "MISLEADING", "blames `dt`, an argument batch() does not have; the NaN is in `t`"),
    "133": ("circuit.simulate('gd', t_eval", "MISLEADING",
            "blames GDEstimator, which the user never called; t_eval is an option of pb.simulate"),
    "244": ("load_model a directory", "CLEAR", "OS error names the path and the problem"),
    "274": ("identify with q = 1e300", "CLEAR",
            "names the row where the model's maps overflow (same standard as from_data, case 064)"),
    "319": ("detect_stall with decreasing t", "SILENT", "decreasing stamps accepted; report computed on them"),
    "323": ("to_pandas()/excitation()", "MISLEADING",
            "bare numpy reshape message from inside SimulationResult.to_pandas on the library's own (empty) result"),
    "324": ("identify with t as numeric strings", "MISLEADING",
            "says 'first bad value '0.00'', which is a valid number stored as text"),
}

FIXES = {
    "046": "AbstractEstimator.state setter (estimators/base.py): coerce with real_array('state', ...) instead of "
           "np.asarray(value, dtype=float), which drops the imaginary part with only a ComplexWarning.",
    "055": "StandardLRE.__init__ (regression.py): validate n, n_p, n_w, q with model._positive_int; int(2.7) truncates to 2.",
    "056": "StandardLRE.__init__: same check; int('2') silently parses text.",
    "071": "SampledRegression.step: check x, u_p, y_p finite (as start() does) before evaluating the filter inputs, "
           "naming the array; today only the filter inputs are checked.",
    "072": "SampledRegression.step: refuse bool/np.bool_ dt (reuse AbstractEstimator._check_dt); True becomes dt = 1.0.",
    "333": "FilteredRegression.from_data: y_p=None silently means zeros; require y_p when the power balance's b_s / phi_s "
           "read it (probe them with a perturbed y_p), or at least warn when Y is identically 0.",
    "338": "linalg.adjugate: coerce with finite_array('A', A) (refuses complex, text, NaN) instead of "
           "np.ascontiguousarray(A, dtype=float).",
    "110": "ClosedLoop.sources (loop): coerce with real_array('sources', ...); np.asarray(dtype=float) drops the "
           "imaginary part.",
    "113": "ClosedLoop.dynamics / output: coerce f, g, h, j results with real_array (refuse complex / text), not "
           "np.asarray(dtype=float).",
    "116": "CertaintyEquivalentController.__call__ (control.py): coerce beta's return with "
           "real_array('beta (controller)', ...); complex u is truncated to its real part.",
    "117": "CertaintyEquivalentController.__call__: same real_array check; np.asarray('1.0', dtype=float) parses text.",
    "118": "CertaintyEquivalentController.__call__: refuse None ('beta returned None: missing return?'); "
           "np.asarray(None, dtype=float) is nan, so the message blames a NaN the user never produced.",
    "119": "ClosedLoop.rhs / _controls: wrap exceptions raised by user functions during the run "
           "(beta, f, g, h, sources, noise) as ValueError('beta (controller) raised ZeroDivisionError: ... at t = ...'), "
           "as Plant already does at its probe point; today a raw ZeroDivisionError escapes 16 frames deep from solve_ivp.",
    "161": "ClosedLoop.__init__: call controller.recover(estimate0) and check it returns shape (plant.q,) naming "
           "`recover`; today beta gets a short theta and the user's own code raises IndexError.",
    "112": "simulate._integrate: bound the work of the non-finite restart loop (up to 200 restarts, each re-integrating "
           "LSODA up to the singularity: >5 min where plain solve_ivp takes 21 s); add max_nfev / a wall-clock limit, "
           "or stop when the bracket does not shrink, and return status -2 naming the plant field.",
    "315": "simulate: no limit on the work of a run (t_final=1e300 runs on indefinitely); add max_nfev / max_steps "
           "(status -2 when exceeded) or refuse horizons that cannot be integrated.",
    "126": "ClosedLoop.initial_state: when x0 is finite but the filter start z0 overflows, name x0 "
           "('x0 = [1e300]: phi(x0) overflows float64') instead of the internal 'z (regression filter state)'.",
    "149": "Same check as 126 (initial_state shared by engine='fast').",
    "137": "Example.simulate (examples/_common.py): validate x0 with as_vector('x0', x0, plant.n) instead of "
           "np.asarray(x0, dtype=float), which raises numpy's bare 'could not convert string to float'.",
    "133": "Example.simulate: accept pb.simulate's t_eval / max_step, or reject unknown options itself; today **gains "
           "forwards them to the estimator constructor, which is blamed.",
    "142": "fast.simulate_fast with a fixed dt: say 'fixed step dt = 0.1 too large: non-finite at t = 0.1; reduce dt' "
           "('step size collapsed' is wrong for a fixed step) and correct the docstring's 'any dt is stable' "
           "(dt >= 0.1 fails on the circuit, dt = 0.02 works).",
    "162": "ClosedLoop.__init__ / _collect: check x_star(t) finite (name x_star and t); a NaN reference is returned with "
           "status 0.",
    "189": "BandLimitedNoise.__init__: bound n = t_final * rate (e.g. <= 1e8 samples) and name t_final and rate; "
           "numpy says only 'Maximum allowed size exceeded'.",
    "209": "check_monotone (symbolic/monotone.py): check G and its Jacobian finite at every screening point and raise "
           "ValueError naming G and the point (or drop those points) before the eigen/SVD step raises LinAlgError.",
    "211": "check_monotone: validate n_samples, max_cells, n_certify with integer_arg (>= 0 / >= 1) before sampling; "
           "numpy says 'negative dimensions are not allowed'.",
    "305": "check_monotone: pass each entry of a list G through values.to_expr so a string entry is named "
           "('G[0]: ... got the string ...'); 'got list' contradicts the docstring (lists are accepted).",
    "269": "identify: detect a zero / unexciting regressor (Omega^T Omega ~ 0) before the second stage and raise "
           "'the data cannot separate parameter(s) [...] (no excitation)', as README promises, instead of "
           "'second stage: no start gave a finite theta' after overflow warnings.",
    "336": "identify: check the PBEP least-squares residual before the IV / OE steps; when Omega G explains ~0 % of Y say "
           "the log does not satisfy the model's power balance (columns swapped? units? wrong model?) instead of "
           "blaming excitation / instability.",
    "324": "identification.data.read_log: when pd.to_numeric succeeds on the whole column, convert it (or say 'numbers "
           "stored as text; use pd.to_numeric') instead of naming '0.00' as the first bad value.",
    "043": "AbstractEstimator.batch: check t finite (np.isfinite) with the strictly-increasing check and name t and the "
           "row; np.diff(NaN) <= 0 is False, so the NaN reaches update() as dt.",
    "319": "diagnostics.detect_stall: require t finite and strictly increasing (filterbank.check_times).",
    "320": "diagnostics.detect_stall: refuse (or report) non-finite rate values instead of np.where(isfinite, r, 0), "
           "which turns a NaN record into 'stalled'.",
    "323": "SimulationResult.to_pandas (results.py): handle N = 0 (reshape(N, p * m) instead of reshape(N, -1)); "
           "same for excitation() on an empty result.",
}


def main():
    recs = [json.loads(ln) for ln in (REVIEW / "results.jsonl").read_text().splitlines() if ln.strip()]
    recs = [r for r in recs if "kind" in r]
    recs.sort(key=lambda r: r["id"])
    for r in recs:
        r["final"] = r["auto"]
        r["note"] = ""
        if r["id"] in OVERRIDES:
            start, cls, why = OVERRIDES[r["id"]]
            assert r["desc"].startswith(start), (r["id"], r["desc"], start)
            r["final"], r["note"] = cls, f"(hand-classified: {why})"
        if r.get("marker_exists"):
            r["final"] = "EXECUTED"
        assert r["final"] in ORDER, (r["id"], r["final"], r["desc"])
    counts = Counter(r["final"] for r in recs)
    n = len(recs)
    good = counts["CLEAR"] + counts["CORRECT"]
    fails = [r for r in recs if r["final"] not in ("CLEAR", "CORRECT")]
    for r in fails:
        assert r["id"] in FIXES, ("no fix for", r["id"], r["desc"])

    def outcome(r):
        if r["kind"] in ("exc", "hang"):
            text = f"{r['exc_type']}: {r['message'][:150]}"
        else:
            text = r["summary"][:200]
        return text.replace("|", "\\|").replace("\n", " ")

    commit = (REVIEW / "snap" / "COMMIT").read_text().strip()
    lines = [
        "# powerbalance: independent hostile-input table",
        "",
        f"Library: `powerbalance` 0.1.0, committed tree `{commit[:10]}` (HEAD of /work/main when the table was run; "
        "the working tree was being edited concurrently, so the committed tree was exported read-only with "
        "`git archive` to /tmp/review/snap and imported via PYTHONPATH; nothing under /work/main was modified). "
        "All 33 failing cases were re-run on the later commit `860382a` (exported the same way): every one "
        "reproduces (the two hangs still exceed 90 s).",
        "",
        "Harness: `/tmp/review/hostile.py` (`python hostile.py run`; `one ID`; `rerun ID`), raw records in "
        "`results.jsonl`, this file from `make_table.py`. Each case runs in a child process with a 75 s no-progress "
        "watchdog (a killed case is a hang > 60 s). Classes are assigned automatically (exception type; message "
        "keywords naming the culprit; result checks against known answers) and every non-trivial one was reviewed "
        "by hand; hand-classified rows say so. Payload cases use "
        "`__import__('os').system('touch /tmp/review/PWNED_<case>')` (or `open(..., 'w')`) and check that the marker "
        "file never appears.",
        "",
        "## Summary",
        "",
        "| class | count |",
        "|---|---|",
    ]
    for c in ORDER:
        lines.append(f"| {c} | {counts.get(c, 0)} |")
    lines += [f"| **total** | **{n}** |", "",
              f"CLEAR + CORRECT: {good} / {n} = **{100.0 * good / n:.1f} %**", "",
              "### Every case that is not CLEAR or CORRECT, with the suggested fix", "",
              "| id | layer | input | class | message / result | suggested fix |", "|---|---|---|---|---|---|"]
    for r in sorted(fails, key=lambda r: (ORDER.index(r["final"]), r["id"])):
        lines.append(f"| {r['id']} | {r['layer']} | {r['desc']} | {r['final']} | {outcome(r)} | {FIXES[r['id']]} |")
    lines += ["", "## Full table", "",
              "| id | layer | input | class | exception type and message (first 150 chars) / result summary |",
              "|---|---|---|---|---|"]
    for r in recs:
        extra = f" {r['note']}" if r["note"] else ""
        if r.get("marker") is not None or r["layer"] == "malicious":
            extra += " [payload marker absent]" if not r.get("marker_exists") else " [PAYLOAD EXECUTED]"
        lines.append(f"| {r['id']} | {r['layer']} | {r['desc']} | {r['final']} | {outcome(r)}{extra} |")
    (REVIEW / "table.md").write_text("\n".join(lines) + "\n")
    print(dict(counts), f"share {good}/{n} = {100.0 * good / n:.1f} %")
    for r in sorted(fails, key=lambda r: (ORDER.index(r["final"]), r["id"])):
        print(r["id"], r["final"], r["desc"])


if __name__ == "__main__":
    main()
