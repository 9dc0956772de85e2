#!/usr/bin/env bash
# Do two boneset binaries give the same result documents? For a refactoring that must not
# change behaviour: the documents must be byte-identical except `elapsed_ms`.
#
#   scripts/same-results.sh NEW_BINARY OLD_BINARY [WORK_DIR]
#   SYNTH=BINARY scripts/same-results.sh ...   (the cases from another binary's synth, for
#                                               two binaries older than its options)
#
# Generates cases with NEW_BINARY's `synth` (3-5 fragments, CT-like shells and solids, bone
# loss, annotation gaps, a dropped fragment; without lines and as labelled volumes, so the
# engine finds the lines), reconstructs each with both binaries and
# compares the documents with `elapsed_ms` removed. Exit status 1 if any differs or fails.
set -euo pipefail
NEW=$1
OLD=$2
SYNTH=${SYNTH:-$NEW}
OUT=${3:-$(mktemp -d)}
mkdir -p "$OUT"

gen() { # name, synth options...
    local name=$1
    shift
    "$SYNTH" synth --out "$OUT/cases-$name" "$@" >/dev/null 2>&1
}
gen f3 --count 3 --fragments 3 --seed 11
gen f4 --count 3 --fragments 4 --seed 12
gen f5 --count 3 --fragments 5 --seed 13
gen shell --count 2 --fragments 4 --kind ct-shell --seed 14
gen solid --count 2 --fragments 4 --kind solid --seed 15
gen lost --count 2 --fragments 4 --bone-loss 1 --seed 16
gen gaps --count 2 --fragments 4 --gap-fraction 0.25 --gap-fragments 0.5 --seed 17
gen drop --count 2 --fragments 5 --drop-fragment --seed 18
# Lines found by the engine: CT-like solids and shells with their lines taken out, and
# labelled volumes (fragments as a segmentation leaves them).
gen solid-found --count 2 --fragments 4 --kind solid --seed 19
gen shell-found --count 2 --fragments 3 --kind ct-shell --seed 20
for m in "$OUT"/cases-*-found/case-*/case/case.json; do
    python3 - "$m" <<'PY'
import json, sys
m = json.load(open(sys.argv[1]))
for f in m["fragments"]:
    f.pop("fracture_lines", None)
json.dump(m, open(sys.argv[1], "w"), indent=1)
PY
done
gen volume --count 2 --fragments 4 --kind solid --format volume --seed 21

same=0
refused=0
bad=0
for c in "$OUT"/cases-*/case-*/case; do
    n=$(basename "$(dirname "$(dirname "$c")")")_$(basename "$(dirname "$c")")
    new_ok=true
    old_ok=true
    "$NEW" reconstruct "$c" --out "$OUT/$n.new.json" >/dev/null 2>"$OUT/$n.new.err" || new_ok=false
    "$OLD" reconstruct "$c" --out "$OUT/$n.old.json" >/dev/null 2>"$OUT/$n.old.err" || old_ok=false
    if ! $new_ok || ! $old_ok; then
        # A case both refuse with the same message behaves the same.
        if ! $new_ok && ! $old_ok && diff -q "$OUT/$n.new.err" "$OUT/$n.old.err" >/dev/null; then
            same=$((same + 1))
            refused=$((refused + 1))
        else
            echo "FAILED to reconstruct: $n (new ok: $new_ok, old ok: $old_ok)"
            bad=$((bad + 1))
        fi
        continue
    fi
    # The documents as written, less the one field that measures the run, not its result.
    if diff -q <(sed -E 's/"elapsed_ms": *[0-9.]+//' "$OUT/$n.new.json") \
        <(sed -E 's/"elapsed_ms": *[0-9.]+//' "$OUT/$n.old.json") >/dev/null; then
        same=$((same + 1))
    else
        echo "DIFFERENT: $n ($OUT/$n.new.json, $OUT/$n.old.json)"
        bad=$((bad + 1))
    fi
done
echo "identical except elapsed_ms: $same ($refused of them refused by both with the same message); different or failed: $bad (in $OUT)"
[ "$bad" -eq 0 ] && [ "$same" -gt 0 ]
