#!/usr/bin/env bash
# The container image, built and run for real without a Docker engine.
#
#   bash deploy/image-check.sh
#
# 1. base images made from Debian's packages (no registry can be reached): the runtime base is
#    a debuerreotype "slim" bookworm root filesystem (the tool the official debian images are
#    made with); the build stage's Rust image is that root filesystem plus gcc, libc6-dev and
#    this machine's Rust toolchain of the version the Dockerfile's BUILD_IMAGE names;
# 2. the real Dockerfile, both stages, `cargo build --locked`, with buildah
#    (`--isolation chroot --network host --format docker`) and the two base images as build
#    arguments; the crates come from this machine's cargo registry, put into the build's
#    cargo cache mount, so the build downloads none;
# 3. the image: its size (goal: under 120 MB), a non-root user, tini, both binaries start in
#    the runtime root filesystem;
# 4. the service, started from the image's root filesystem the way a container runtime (and
#    deploy/kubernetes) would: tini as PID 1 of its own PID, mount and network namespaces, uid
#    10001 without privileges, read-only root, /tmp a small tmpfs, the data directory
#    bind-mounted, the image's environment and entrypoint plus an API key. The image's
#    HEALTHCHECK command runs in that container and must pass, one job goes through the HTTP
#    API, SIGTERM to tini must end in a graceful shutdown with exit 0 within the Kubernetes
#    terminationGracePeriodSeconds, also while a job runs (it is handed back and finished by
#    the next start).
# (`podman run` itself fails in this sandbox: crun cannot set RLIMIT_NOFILE.)
#
# Where buildah, debuerreotype, root or the namespaces cannot be had, it says SKIPPED; with
# BONESET_REQUIRE_IMAGE=1 (set by .ci/run) that is a failure.
#
# Settings: BONESET_IMAGE_STORE (default /var/tmp/boneset-image: container storage, the build's
# cache mounts; kept between runs so that a rebuild is warm, delete it to start cold),
# BONESET_IMAGE_TAG (default localhost/boneset:check), BONESET_IMAGE_REBASE=1 (make the base
# images anew), BONESET_DEBIAN_MIRROR (default: the Debian mirror in apt's sources).
set -euo pipefail
cd "$(dirname "$0")/.."


STORE=${BONESET_IMAGE_STORE:-/var/tmp/boneset-image}
TAG=${BONESET_IMAGE_TAG:-localhost/boneset:check}
BASE_RUNTIME=localhost/boneset-base/debian:bookworm-slim
# The image's goal size; over it the check fails.
MAX_MB=120
SUITE=bookworm

START=$(date +%s)
PHASE_START=$START
PHASE=setup
TIMINGS=()
# phase NAME [WHAT]: the previous phase ends (its time is printed and kept), NAME begins.
phase() {
    local now
    now=$(date +%s)
    if [ "$PHASE" != setup ]; then
        TIMINGS+=("$PHASE: $((now - PHASE_START)) s")
        echo "-- $PHASE: $((now - PHASE_START)) s"
    fi
    PHASE=$1
    PHASE_START=$now
    echo "== image: $1${2:+ ($2)}"
}
skip() {
    echo
    echo "################################################################"
    echo "SKIPPED: the container image check: $*"
    echo "################################################################"
    if [ "${BONESET_REQUIRE_IMAGE:-}" = 1 ]; then
        echo "BONESET_REQUIRE_IMAGE=1: a skipped image check is a failure here"
        exit 1
    fi
    exit 0
}
fail() {
    echo "FAILED: image check: $*" >&2
    exit 1
}
# Any other failing command (a refused HTTP request, say) names itself and the service's log.
on_err() {
    echo "FAILED: image check: line $1: $2 (exit $3)" >&2
    local log
    log=$(ls -t "${WORK:-/nonexistent}"/serve-*.log 2>/dev/null | head -1 || true)
    [ -z "$log" ] || { echo "last lines of $log:" >&2; tail -20 "$log" >&2; }
}
trap 'on_err "$LINENO" "$BASH_COMMAND" "$?"' ERR

for tool in buildah debuerreotype-init debootstrap wget unshare nsenter setpriv chroot ip pgrep curl python3 tar gzip sha256sum rustup cargo; do
    command -v "$tool" >/dev/null 2>&1 \
        || [ -x "/usr/share/debuerreotype/scripts/$tool" ] \
        || skip "$tool is not installed (Debian: apt-get install buildah debuerreotype debootstrap wget iproute2 procps curl)"
done
[ "$(id -u)" = 0 ] || skip "needs root (buildah's chroot isolation, mount and PID namespaces)"
unshare --mount --pid --net --fork true 2>/dev/null || skip "cannot make mount, PID and network namespaces here"
DEBUERREOTYPE=/usr/share/debuerreotype/scripts
[ -x "$DEBUERREOTYPE/debuerreotype-init" ] || DEBUERREOTYPE=$(dirname "$(command -v debuerreotype-init)")

mkdir -p "$STORE/tmp"
# Everything buildah keeps (layers, images, RUN --mount=type=cache directories) stays in
# $STORE, apart from any other containers on the machine.
export TMPDIR=$STORE/tmp
BUILDAH=(buildah --root "$STORE/storage" --runroot "$STORE/run" --storage-driver overlay)
"${BUILDAH[@]}" images >/dev/null 2>&1 || skip "buildah cannot open its storage in $STORE (overlay)"
# Working containers an interrupted run left behind (this storage is the check's own).
"${BUILDAH[@]}" rm --all >/dev/null 2>&1 || true

# The mirror apt here uses (Debian's packages are reachable; nothing else is).
MIRROR=${BONESET_DEBIAN_MIRROR:-$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.sources /etc/apt/sources.list.d/*.list 2>/dev/null \
    | grep -E '^(URIs:|deb )' | grep -oE 'https?://[^ ]+/debian/?( |$)' | grep -v -- '-security' | head -1 | tr -d ' ' || true)}
MIRROR=${MIRROR%/}
[ -n "$MIRROR" ] || MIRROR=http://deb.debian.org/debian

# The toolchain the Dockerfile's build stage names (rust:<version>-slim-bookworm).
RUST_VERSION=$(sed -nE 's/^ARG BUILD_IMAGE=rust:([0-9.]+)-slim-bookworm.*/\1/p' Dockerfile)
[ -n "$RUST_VERSION" ] || fail "cannot read the Rust version from the Dockerfile's BUILD_IMAGE default"
TOOLCHAIN=$(rustup toolchain list -v 2>/dev/null | awk -v v="$RUST_VERSION" '$1 ~ "^"v"(\\.0)?-x86_64-unknown-linux-gnu" || $1 ~ "^stable" {print $NF; exit}' || true)
if [ -z "$TOOLCHAIN" ] || ! "$TOOLCHAIN/bin/rustc" --version | grep -q "^rustc $RUST_VERSION"; then
    skip "no Rust $RUST_VERSION toolchain on this machine to make the build stage's image from (rustup toolchain install $RUST_VERSION)"
fi
BASE_BUILD=localhost/boneset-base/rust:$RUST_VERSION-$SUITE

# ---- 1. base images ----------------------------------------------------------------------
phase "base images" "debuerreotype $SUITE from $MIRROR, Rust $RUST_VERSION from $TOOLCHAIN"
have_image() { "${BUILDAH[@]}" inspect --type image "$1" >/dev/null 2>&1; }
if [ "${BONESET_IMAGE_REBASE:-}" = 1 ]; then
    "${BUILDAH[@]}" rmi -f "$BASE_BUILD" "$BASE_RUNTIME" >/dev/null 2>&1 || true
fi
if ! have_image "$BASE_RUNTIME"; then
    # As the official debian:<suite>-slim is made: minbase debootstrap, the container
    # minimizing config (apt cleans up after itself, no daemons started), the suite's
    # updates and security updates, docs/man/locales excluded, apt lists not kept.
    rm -rf "$STORE/rootfs"
    nice -n 19 "$DEBUERREOTYPE/debuerreotype-init" --non-debian \
        --keyring /usr/share/keyrings/debian-archive-keyring.gpg \
        "$STORE/rootfs" "$SUITE" "$MIRROR" >"$STORE/debuerreotype.log" 2>&1 \
        || { tail -30 "$STORE/debuerreotype.log"; fail "debuerreotype-init (debootstrap) from $MIRROR failed"; }
    "$DEBUERREOTYPE/debuerreotype-minimizing-config" "$STORE/rootfs"
    # The sources the official image has (debuerreotype-debian-sources-list insists on
    # snapshot.debian.org, which cannot be reached here), on the mirror apt here uses.
    rm -f "$STORE/rootfs/etc/apt/sources.list"
    cat >"$STORE/rootfs/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $MIRROR
Suites: $SUITE $SUITE-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: $MIRROR-security
Suites: $SUITE-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
    "$DEBUERREOTYPE/debuerreotype-apt-get" "$STORE/rootfs" update -qq
    "$DEBUERREOTYPE/debuerreotype-apt-get" "$STORE/rootfs" dist-upgrade -yqq >>"$STORE/debuerreotype.log" 2>&1
    "$DEBUERREOTYPE/debuerreotype-slimify" "$STORE/rootfs"
    "$DEBUERREOTYPE/debuerreotype-tar" "$STORE/rootfs" "$STORE/rootfs.tar"
    rm -rf "$STORE/rootfs"
    # buildah has no `import`: a scratch container with the root filesystem added, the
    # environment the official image sets, committed.
    ctr=$("${BUILDAH[@]}" from scratch)
    "${BUILDAH[@]}" add "$ctr" "$STORE/rootfs.tar" / >/dev/null
    "${BUILDAH[@]}" config --cmd '["bash"]' \
        --env PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin "$ctr"
    "${BUILDAH[@]}" commit --quiet --format docker --rm "$ctr" "$BASE_RUNTIME" >/dev/null
    rm -f "$STORE/rootfs.tar"
fi
echo "runtime base: $BASE_RUNTIME"
if ! have_image "$BASE_BUILD"; then
    # What rust:<version>-slim-bookworm holds (gcc and libc6-dev for the linker, the CA
    # bundle, cargo and rustc on PATH with CARGO_HOME=/usr/local/cargo), made from the runtime
    # base so both stages have the same glibc, with this machine's toolchain: rustc, cargo and
    # the standard library, not the docs. CARGO_NET_OFFLINE: the crates come from the cache
    # mount seeded below, the build reaches no registry.
    ctr=$("${BUILDAH[@]}" from --pull=never --quiet "$BASE_RUNTIME")
    nice -n 19 "${BUILDAH[@]}" run --isolation chroot --network host "$ctr" -- sh -c \
        'apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends gcc libc6-dev ca-certificates >/dev/null && rm -rf /var/lib/apt/lists/*'
    tar -C "$TOOLCHAIN" -cf "$STORE/toolchain.tar" bin/cargo bin/rustc bin/rustdoc lib
    "${BUILDAH[@]}" add "$ctr" "$STORE/toolchain.tar" /usr/local/rust >/dev/null
    rm -f "$STORE/toolchain.tar"
    "${BUILDAH[@]}" run --isolation chroot "$ctr" -- sh -c \
        'mkdir -p /usr/local/cargo/bin && for b in cargo rustc rustdoc; do ln -s /usr/local/rust/bin/$b /usr/local/cargo/bin/$b; done && /usr/local/cargo/bin/rustc --version && /usr/local/cargo/bin/cargo --version'
    "${BUILDAH[@]}" config \
        --env CARGO_HOME=/usr/local/cargo \
        --env CARGO_NET_OFFLINE=true \
        --env PATH=/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        --env RUST_VERSION="$("$TOOLCHAIN/bin/rustc" --version | awk '{print $2}')" \
        "$ctr"
    "${BUILDAH[@]}" commit --quiet --format docker --rm "$ctr" "$BASE_BUILD" >/dev/null
fi
echo "build base: $BASE_BUILD"

# ---- 2. the image ------------------------------------------------------------------------
phase build "the Dockerfile, both stages, cargo build --locked"
# The Dockerfile's cargo registry cache mount (RUN --mount=type=cache,
# target=/usr/local/cargo/registry) is a directory under $TMPDIR/buildah-cache (buildah's
# layout): seeded from this machine's registry, after `cargo fetch --locked` made sure every
# crate of Cargo.lock is there, the offline build downloads nothing. Its other cache mount,
# /src/target, stays between runs: a rebuild compiles only what changed.
cargo fetch --locked --quiet
CARGO_REGISTRY=${CARGO_HOME:-$HOME/.cargo}/registry
REGISTRY_MOUNT=$TMPDIR/buildah-cache/usr/local/cargo/registry
mkdir -p "$REGISTRY_MOUNT"
cp -a -u "$CARGO_REGISTRY/index" "$CARGO_REGISTRY/cache" "$REGISTRY_MOUNT/"
t0=$(date +%s)
nice -n 19 "${BUILDAH[@]}" build --isolation chroot --network host --format docker --layers --pull=never \
    --build-arg BUILD_IMAGE="$BASE_BUILD" --build-arg RUNTIME_IMAGE="$BASE_RUNTIME" \
    -t "$TAG" -f Dockerfile . >"$STORE/build.log" 2>&1 \
    || { tail -40 "$STORE/build.log"; fail "the image did not build (log: $STORE/build.log)"; }
grep -E 'Finished|Compiling boneset' "$STORE/build.log" || true
echo "$(grep -c -- '--> Using cache' "$STORE/build.log" || true) of $(grep -c '^\[[0-9]/[0-9]\] STEP' "$STORE/build.log") steps from buildah's layer cache"
echo "built $TAG in $(($(date +%s) - t0)) s"

# ---- 3. what the image is ----------------------------------------------------------------
phase inspect "size, user, tini, binaries in the runtime root filesystem"
WORK=$(mktemp -d "$STORE/tmp/check.XXXXXX")
CTR=
cleanup() {
    local pid
    # PID 1 of a container: killing it ends everything in its PID namespace.
    for pid in ${INIT_PIDS:-}; do kill -KILL "$pid" 2>/dev/null || true; done
    if [ -n "$CTR" ]; then
        "${BUILDAH[@]}" umount "$CTR" >/dev/null 2>&1 || true
        "${BUILDAH[@]}" rm "$CTR" >/dev/null 2>&1 || true
    fi
    rm -rf "$WORK"
}
trap cleanup EXIT
"${BUILDAH[@]}" inspect --type image "$TAG" >"$WORK/inspect.json"
# The image's configuration as a container runtime reads it (Docker format).
python3 - "$WORK/inspect.json" "$WORK" <<'EOF'
import json, shlex, sys
doc = json.load(open(sys.argv[1]))
cfg = (doc.get("Docker") or {}).get("config") or doc["OCIv1"]["config"]
hc = cfg.get("Healthcheck") or {}
out = {
    "IMG_USER": cfg.get("User", ""),
    "IMG_WORKDIR": cfg.get("WorkingDir") or "/",
    "IMG_STOPSIGNAL": cfg.get("StopSignal", ""),
    "IMG_HC_TIMEOUT": str(int(hc.get("Timeout", 30 * 10**9) // 10**9)),
}
with open(sys.argv[2] + "/image.env", "w") as f:
    for k, v in out.items():
        f.write(f"{k}={shlex.quote(v)}\n")
    f.write("IMG_ENV=(" + " ".join(shlex.quote(e) for e in cfg.get("Env") or []) + ")\n")
    argv = (cfg.get("Entrypoint") or []) + (cfg.get("Cmd") or [])
    f.write("IMG_ARGV=(" + " ".join(shlex.quote(a) for a in argv) + ")\n")
    test = hc.get("Test") or []
    if test[:1] == ["CMD-SHELL"]:
        test = ["/bin/sh", "-c", test[1]]
    elif test[:1] == ["CMD"]:
        test = test[1:]
    else:
        test = []
    f.write("IMG_HEALTHCHECK=(" + " ".join(shlex.quote(a) for a in test) + ")\n")
EOF
# shellcheck disable=SC1091
. "$WORK/image.env"
# The size `docker images` shows: the uncompressed layers, as `docker save` writes them; and
# what a registry stores and a node pulls (gzip).
"${BUILDAH[@]}" push --quiet "$TAG" "docker-archive:$WORK/image.tar:$TAG"
SIZE=$(stat -c %s "$WORK/image.tar")
GZ_SIZE=$(nice -n 19 gzip -c "$WORK/image.tar" | wc -c)
rm -f "$WORK/image.tar"
mb() { python3 -c "print(f'{$1 / 1e6:.1f}')"; }
SIZE_MB=$(mb "$SIZE")
echo "image $TAG: $SIZE_MB MB (compressed $(mb "$GZ_SIZE") MB; goal: under $MAX_MB MB)"
echo "user: '$IMG_USER', workdir: $IMG_WORKDIR, stop signal: ${IMG_STOPSIGNAL:-SIGTERM}"
echo "entrypoint + cmd: ${IMG_ARGV[*]}"
echo "healthcheck: ${IMG_HEALTHCHECK[*]}"
python3 -c "import sys; sys.exit(0 if $SIZE < $MAX_MB * 1e6 else 1)" || fail "the image is $SIZE_MB MB, over the goal of $MAX_MB MB"
IMG_UID=${IMG_USER%%:*}
IMG_GID=${IMG_USER#*:}
[ "$IMG_GID" != "$IMG_USER" ] || IMG_GID=$IMG_UID
case "$IMG_UID" in
    '' | 0 | root) fail "the image runs as root (USER '$IMG_USER'): set a numeric non-root USER" ;;
    *[!0-9]*) fail "the image's USER '$IMG_USER' is not numeric: Kubernetes' runAsNonRoot cannot check a name" ;;
esac
[ "$IMG_UID" = 10001 ] || fail "the image runs as uid $IMG_UID; deploy/kubernetes expects runAsUser 10001"
[ "${IMG_ARGV[0]:-}" = /usr/bin/tini ] || fail "the entrypoint is '${IMG_ARGV[0]:-}', not tini: SIGTERM would not be forwarded and zombies not reaped"
[ "${#IMG_HEALTHCHECK[@]}" -gt 0 ] || fail "the image has no HEALTHCHECK"

CTR=$("${BUILDAH[@]}" from --pull=never --quiet "$TAG")
R=$("${BUILDAH[@]}" mount "$CTR")
[ -x "$R/usr/bin/tini" ] || fail "tini is missing from the image (/usr/bin/tini)"
# Both binaries run in the image's own root filesystem as the image's user: a glibc or
# shared library the runtime stage lacks shows here, not in production.
in_image() { chroot --userspec="$IMG_UID:$IMG_GID" "$R" /usr/bin/env -i "${IMG_ENV[@]}" "$@"; }
in_image /usr/bin/tini --version || fail "tini does not start in the runtime root filesystem"
in_image /usr/local/bin/boneset --version || fail "boneset does not start in the runtime root filesystem (glibc or library mismatch?)"
# No fault injection in the shipped binary: the failpoints are compiled only for tests
# (cfg(any(test, feature = "test-support")); tests/cli.rs shows that a test build does have
# both the flag and this text, so this check can fail). The flag is unknown to clap, and
# none of the failpoints' text is anywhere in the binary.
FP_OUT=$(in_image /usr/local/bin/boneset serve --failpoint abort_after_claim 2>&1 || true)
grep -q "unexpected argument '--failpoint'" <<<"$FP_OUT" \
    || fail "the image's boneset does not reject --failpoint: $FP_OUT"
# The markers of tests/cli.rs (FAILPOINT_MARKERS): settings' names and messages, text the
# failpoints' code keeps as data.
FP_MARKERS=("BONESET_FAILPOINT" "BONESET_STORE_FAILPOINT" "fault injection is on (tests only)"
    "store failpoint abort_in_result_write is on" "unknown failpoint")
for name in "${FP_MARKERS[@]}"; do
    if grep -q -a -F "$name" "$R/usr/local/bin/boneset"; then
        fail "the image's boneset contains the failpoint text '$name': a test-support build was shipped"
    fi
done
echo "no failpoints: --failpoint rejected, none of their text in the binary"
# A small synthetic case, made by the image's own binary (as .ci/run's schemathesis run does).
in_image /usr/local/bin/boneset synth --out /tmp/synth --count 1 --fragments 3 --seed 3 >/dev/null 2>&1 \
    || fail "boneset synth failed in the runtime root filesystem"
mv "$R/tmp/synth" "$WORK/synth"
# And an 8-fragment one: a job that runs long enough to be stopped by a shutdown (4b).
in_image /usr/local/bin/boneset synth --out /tmp/synth8 --count 1 --fragments 8 --seed 3 >/dev/null 2>&1 \
    || fail "boneset synth (8 fragments) failed in the runtime root filesystem"
mv "$R/tmp/synth8" "$WORK/synth8"

# ---- 4. the service, started from the image ----------------------------------------------
phase run "tini as PID 1, uid $IMG_UID, read-only root, data directory mounted, production defaults"
GRACE=$(sed -nE 's/^ *terminationGracePeriodSeconds: *([0-9]+).*/\1/p' deploy/kubernetes/*/30-deployment.yaml | sort -n | head -1)
[ -n "$GRACE" ] || fail "no terminationGracePeriodSeconds in deploy/kubernetes/*/30-deployment.yaml"
echo "Kubernetes terminationGracePeriodSeconds: $GRACE s"
DATA=$WORK/data
install -d -o "$IMG_UID" -g "$IMG_GID" -m 0700 "$DATA"
KEY=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')
KEY_SHA=$(printf '%s' "$KEY" | sha256sum | cut -d' ' -f1)
HOME_DIR=$(awk -F: -v u="$IMG_UID" '$3 == u {print $6}' "$R/etc/passwd")
# What Kubernetes adds to the image's environment here: the key (from the Secret), HOME.
RUN_ENV=("${IMG_ENV[@]}" "HOME=${HOME_DIR:-/}" "HOSTNAME=boneset-image-check" "BONESET_API_KEYS=imagecheck:$KEY_SHA")
INIT_PIDS=

# The container: own PID, mount and network namespaces (the service listens on the image's
# 0.0.0.0:8080 in its own loopback-only network), the root filesystem read-only
# (readOnlyRootFilesystem), /tmp a 64 MiB tmpfs (the emptyDir), a minimal /dev, the data
# directory bind-mounted, no new privileges, the image's uid/gid, cwd and environment; tini,
# the image's entrypoint, is PID 1. Prints nothing; the service's log goes to $1.
start_container() {
    local log=$1
    shift
    unshare --mount --pid --net --fork --propagation private bash -c '
        set -e
        R=$1 DATA=$2 U=$3 G=$4 WD=$5
        shift 5
        mount --bind "$R" "$R"
        mount --bind "$DATA" "$R/var/lib/boneset"
        mount -t proc -o nosuid,nodev,noexec proc "$R/proc"
        mount -t tmpfs -o nosuid,nodev,size=64m,mode=1777 tmpfs "$R/tmp"
        mount -t tmpfs -o nosuid,noexec,size=64k,mode=0755 tmpfs "$R/dev"
        for d in null zero full random urandom; do
            touch "$R/dev/$d"
            mount --bind "/dev/$d" "$R/dev/$d"
        done
        mount -o remount,bind,ro "$R"
        ip link set lo up
        exec setpriv --no-new-privs chroot --userspec="$U:$G" --groups="$G" "$R" \
            /usr/bin/env -i -C "$WD" "$@"
    ' container "$R" "$DATA" "$IMG_UID" "$IMG_GID" "$IMG_WORKDIR" "${RUN_ENV[@]}" "$@" "${IMG_ARGV[@]}" \
        >"$log" 2>&1 &
    UNSHARE=$!
    # PID 1 of the container, as the host sees it, once it is tini.
    INIT=
    for _ in $(seq 1 100); do
        INIT=$(pgrep -P "$UNSHARE" | head -1 || true)
        if [ -n "$INIT" ] && [ "$(cat "/proc/$INIT/comm" 2>/dev/null)" = tini ]; then
            break
        fi
        INIT=
        sleep 0.1
    done
    [ -n "$INIT" ] || { pkill -KILL -P "$UNSHARE" || true; cat "$log"; fail "the container did not start tini"; }
    INIT_PIDS="$INIT_PIDS $INIT"
}
# The image's HEALTHCHECK command as a container runtime runs it: in the running container's
# namespaces and root, as its user, with its environment (plus the assignments given), under
# the HEALTHCHECK's timeout.
healthcheck() {
    timeout "$IMG_HC_TIMEOUT" nsenter --target "$INIT" --mount --net --pid --root --wd -S "$IMG_UID" -G "$IMG_GID" \
        /usr/bin/env -i "${RUN_ENV[@]}" "$@" "${IMG_HEALTHCHECK[@]}"
}
# An HTTP client in the container's network namespace (the host's curl, the image has none).
api() { nsenter --target "$INIT" --net curl -sS --max-time 60 "$@"; }
B=http://127.0.0.1:8080
wait_healthy() {
    for _ in $(seq 1 300); do
        api -o /dev/null -f "$B/healthz" 2>/dev/null && return 0
        kill -0 "$UNSHARE" 2>/dev/null || { cat "$1"; fail "the service exited during start-up"; }
        sleep 0.1
    done
    cat "$1"
    fail "the service did not answer /healthz within 30 s (the HEALTHCHECK's start period)"
}
# SIGTERM to PID 1 (tini), as the kubelet sends; the service must exit 0 within the pod's
# terminationGracePeriodSeconds (after it Kubernetes sends SIGKILL).
stop_container() {
    local log=$1 t0 rc=0
    t0=$(date +%s.%N)
    kill -TERM "$INIT"
    for _ in $(seq 1 $((GRACE * 10))); do
        kill -0 "$UNSHARE" 2>/dev/null || break
        sleep 0.1
    done
    if kill -0 "$UNSHARE" 2>/dev/null; then
        kill -KILL "$INIT" 2>/dev/null || true
        tail -20 "$log"
        fail "the service did not exit within terminationGracePeriodSeconds ($GRACE s) of SIGTERM: Kubernetes would kill it"
    fi
    wait "$UNSHARE" || rc=$?
    STOP_SECS=$(python3 -c "import time; print(f'{time.time() - $t0:.1f}')")
    [ "$rc" = 0 ] || { tail -20 "$log"; fail "exit status $rc after SIGTERM (want 0)"; }
    echo "SIGTERM -> exit 0 in $STOP_SECS s; the shutdown in the log:"
    grep -E 'shutdown|handed back|stopped|listening' "$log" | python3 -c '
import json, sys
for line in sys.stdin:
    try:
        d = json.loads(line)
    except ValueError:
        print("   ", line.rstrip())
        continue
    f = d.get("fields", {})
    extra = " ".join(f"{k}={v}" for k, v in f.items() if k != "message")
    print("   ", d.get("timestamp", "")[11:23], d.get("level", ""), f.get("message", ""), extra)
'
}
json() { python3 -c "import json, sys; d = json.load(sys.stdin); print($1)"; }
log_has() { grep -q -- "$2" "$1" || { tail -30 "$1"; fail "the log lacks: $2"; }; }

# 4a. production defaults: HEALTHCHECK, keys enforced, one job from upload to scene.
start_container "$WORK/serve-1.log"
wait_healthy "$WORK/serve-1.log"
awk '/^Uid:|^Gid:|^Groups:|^NoNewPrivs:|^CapEff:/' "/proc/$(pgrep -P "$INIT" | head -1)/status" | tr '\n' ' '
echo
PROC_STATUS=/proc/$(pgrep -P "$INIT" | head -1)/status
awk '/^Uid:/ {exit !($2 == u && $3 == u)}' u="$IMG_UID" "$PROC_STATUS" || fail "boneset does not run as uid $IMG_UID"
awk '/^CapEff:/ {exit !($2 == "0000000000000000")}' "$PROC_STATUS" || fail "boneset has capabilities"
[ "$(nsenter --target "$INIT" --pid --mount --root cat /proc/1/comm)" = tini ] || fail "PID 1 in the container is not tini"
healthcheck || fail "the image's HEALTHCHECK command fails against a running service"
echo "HEALTHCHECK passed: ${IMG_HEALTHCHECK[*]}"
# The same command must notice a service that is not there (another port).
if healthcheck BONESET_LISTEN=0.0.0.0:1 2>/dev/null; then
    fail "the HEALTHCHECK command passes with nothing listening: it checks nothing"
fi
[ "$(api -o /dev/null -w '%{http_code}' "$B/v1/jobs/00000000-0000-0000-0000-000000000000")" = 401 ] \
    || fail "production mode: a request without a key was not refused with 401"
AUTH=(-H "Authorization: Bearer $KEY")
# upload CASE_DIR: the new case's id.
upload() {
    local form=(-F "manifest=@$1/case.json") mesh
    for mesh in $(json "' '.join(f['mesh'] for f in d['fragments'])" <"$1/case.json"); do
        form+=(-F "$mesh=@$1/$mesh")
    done
    api -f "${AUTH[@]}" "$B/v1/cases" "${form[@]}" | json 'd["id"]'
}
CASE_ID=$(upload "$WORK/synth/case-0001/case")
CASE8_ID=$(upload "$WORK/synth8/case-0001/case")
JOB1=$(api -f "${AUTH[@]}" "$B/v1/jobs" -H 'Content-Type: application/json' -d "{\"case_id\": \"$CASE_ID\"}" | json 'd["id"]')
api -fN --max-time 300 "${AUTH[@]}" "$B/v1/jobs/$JOB1/events" >"$WORK/events-1.txt"
STATUS=$(api -f "${AUTH[@]}" "$B/v1/jobs/$JOB1" | json 'd["status"]')
[ "$STATUS" = succeeded ] || { tail -20 "$WORK/serve-1.log"; fail "job $JOB1 ended $STATUS, not succeeded"; }
SOLUTIONS=$(api -f "${AUTH[@]}" "$B/v1/jobs/$JOB1/result" | json 'len(d["solutions"])')
[ "$SOLUTIONS" -ge 1 ] || fail "job $JOB1 has no solution"
api -f "${AUTH[@]}" -o "$WORK/best.glb" "$B/v1/jobs/$JOB1/solutions/1/scene.glb"
[ "$(head -c4 "$WORK/best.glb")" = glTF ] || fail "the scene of job $JOB1 is not a GLB"
echo "job $JOB1 (case $CASE_ID): succeeded, $SOLUTIONS solution(s), scene $(stat -c %s "$WORK/best.glb") bytes"
stop_container "$WORK/serve-1.log"
log_has "$WORK/serve-1.log" 'shutdown: no new requests or claims'
# The volume holds what the service wrote, as the image's user; nothing else was writable.
OTHERS=$(find "$DATA" ! -user "$IMG_UID" | head -3)
[ -z "$OTHERS" ] || fail "files in the data directory not owned by uid $IMG_UID: $OTHERS"
echo "data directory: $(find "$DATA" -type f | wc -l) files, $(du -sh "$DATA" | cut -f1), all owned by uid $IMG_UID"

# 4b. SIGTERM while a job runs: it is handed back, exit 0 within the grace period. The image
# has no fault injection, so the job is a real one that lasts: the 8-fragment case (seconds
# to tens of seconds) on one engine thread, with a grace period of 2 s; nothing else differs.
start_container "$WORK/serve-2.log" BONESET_ENGINE_THREADS=1 BONESET_SHUTDOWN_GRACE_SECONDS=2
wait_healthy "$WORK/serve-2.log"
JOB2=$(api -f "${AUTH[@]}" "$B/v1/jobs" -H 'Content-Type: application/json' -d "{\"case_id\": \"$CASE8_ID\"}" | json 'd["id"]')
for _ in $(seq 1 300); do
    STATUS=$(api -f "${AUTH[@]}" "$B/v1/jobs/$JOB2" | json 'd["status"]')
    [ "$STATUS" = queued ] || break
    sleep 0.1
done
[ "$STATUS" = running ] || { tail -20 "$WORK/serve-2.log"; fail "job $JOB2 is $STATUS, not running"; }
echo "job $JOB2 running; SIGTERM"
stop_container "$WORK/serve-2.log"
log_has "$WORK/serve-2.log" 'shutdown: letting running jobs finish'
log_has "$WORK/serve-2.log" 'shutdown: handing the job back'
log_has "$WORK/serve-2.log" 'job handed back to the queue'
echo "job $JOB2 handed back to the queue"

# 4c. the next start (the pod that replaces it, same volume) runs the handed-back job.
start_container "$WORK/serve-3.log"
wait_healthy "$WORK/serve-3.log"
for _ in $(seq 1 600); do
    STATUS=$(api -f "${AUTH[@]}" "$B/v1/jobs/$JOB2" | json 'd["status"]')
    case "$STATUS" in queued | running) sleep 0.5 ;; *) break ;; esac
done
[ "$STATUS" = succeeded ] || { tail -20 "$WORK/serve-3.log"; fail "the handed-back job $JOB2 ended $STATUS after the restart, not succeeded"; }
echo "job $JOB2 succeeded after the restart"
stop_container "$WORK/serve-3.log"

phase summary
echo "image check passed: $TAG, $SIZE_MB MB (compressed $(mb "$GZ_SIZE") MB), total $(($(date +%s) - START)) s"
printf '    %s\n' "${TIMINGS[@]}"
