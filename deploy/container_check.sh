#!/usr/bin/env bash
# The container image and the manifests, run for real with podman:
#   bash deploy/container_check.sh [all|compose|kube]      (root; all by default)
# 1. installs what it needs (podman, runc, mmdebstrap from apt; podman-compose and mcap from
#    pip into its own venv), makes a local base image (deploy/container_base.sh) and builds
#    gcrl:0.1.0 and gcrl-router:0.1.0 from the Dockerfile;
# 2. compose: deploy/compose.yaml with podman-compose (router, detector, learner, two actors,
#    each its own container; TLS and a fresh password) trains a small CPU run to its budget;
#    checks every role was alive and exited 0, the archive opens with mcap's reader and with
#    gcrl inspect, and the password is in no command line, container spec, log or manifest;
# 3. kube: deploy/k8s/* with podman kube play, the same way, as far as podman takes them
#    (no Services, StatefulSets or GPU limits there: see deploy/README.md).
# Everything is torn down at the end. Where podman cannot be installed or run (not root, no
# apt-get) it says so and exits 0. State and logs: $GCRL_CHECK_DIR (/var/tmp/gcrl-container-check).
# Heavy steps run under nice -n 19.
set -euo pipefail
cd "$(dirname "$0")/.."
what="${1:-all}"
STATE="${GCRL_CHECK_DIR:-/var/tmp/gcrl-container-check}"
VERSION="$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml | head -1)"
IMAGE="gcrl:$VERSION"
ROUTER_IMAGE="gcrl-router:$VERSION"
BASE="localhost/gcrl-base:bookworm"
PROJECT=gcrl-check
STEPS="${GCRL_CHECK_STEPS:-1024}"
NICE=(nice -n 19)
failures=0
passes=0
t0=$(date +%s)

say() { echo "[container_check $(( $(date +%s) - t0 ))s] $*"; }
skip() { echo "container check SKIPPED: $*"; exit 0; }
fail() { say "FAIL: $*"; failures=$((failures + 1)); }
ok() { say "ok: $*"; passes=$((passes + 1)); }

# --- what it needs ---------------------------------------------------------------------
[ "$(id -u)" = 0 ] || skip "needs root (rootful podman; apt-get to install it)"
if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v mmdebstrap >/dev/null; then
    command -v apt-get >/dev/null || skip "podman is not installed and there is no apt-get to install it"
    say "installing podman, runc, mmdebstrap (apt-get)"
    { "${NICE[@]}" timeout 300 apt-get update -qq && DEBIAN_FRONTEND=noninteractive "${NICE[@]}" timeout 600 \
        apt-get install -y -qq podman runc mmdebstrap openssl >/dev/null; } || skip "apt-get could not install podman"
fi
mkdir -p "$STATE"
# runc, not crun (crun refuses this kernel's mixed cgroups); default ulimits within the host's hard limits.
cat > "$STATE/containers.conf" <<CONF
[containers]
default_ulimits = ["nofile=$(ulimit -Hn):$(ulimit -Hn)", "nproc=32768:32768"]
[engine]
runtime = "runc"
CONF
export CONTAINERS_CONF="$STATE/containers.conf"
podman info >/dev/null 2>&1 || skip "podman is installed but cannot run here: $(podman info 2>&1 | tail -1)"
if [ ! -x "$STATE/tools/bin/podman-compose" ]; then
    say "installing podman-compose and mcap (pip, into $STATE/tools)"
    python3 -m venv "$STATE/tools"
    "${NICE[@]}" timeout 300 "$STATE/tools/bin/pip" install -q "podman-compose>=1.1" "mcap>=1.1" pyyaml \
        || skip "pip could not install podman-compose"
fi
TOOLS="$STATE/tools/bin"
helper() { "$TOOLS/python" deploy/container_check.py "$@"; }

# --- the image -------------------------------------------------------------------------
bash deploy/container_base.sh "$BASE"
build_args=(--build-arg BASE="$BASE" --network=host)
# pip inside the build: the host's CA bundle, and its wheel directory where it has one (the CPU build of torch).
[ -f /etc/ssl/certs/ca-certificates.crt ] && build_args+=(-v /etc/ssl/certs/ca-certificates.crt:/etc/ssl/certs/ca-certificates.crt:ro)
if [ -d /opt/wheels ] && ls /opt/wheels/torch-*+cpu-*.whl >/dev/null 2>&1; then
    build_args+=(-v /opt/wheels:/wheels:ro --build-arg PIP_FIND_LINKS=/wheels --build-arg TORCH_CPU_INDEX=)
fi
start=$(date +%s)
if [ "${GCRL_CHECK_REUSE_IMAGES:-0}" = 1 ] && podman image exists "$IMAGE" && podman image exists "$ROUTER_IMAGE"; then
    say "GCRL_CHECK_REUSE_IMAGES=1: using the images built before"
else
    "${NICE[@]}" timeout 1500 podman build -q "${build_args[@]}" -t "$IMAGE" . >/dev/null
    "${NICE[@]}" timeout 600 podman build -q "${build_args[@]}" --target router -t "$ROUTER_IMAGE" . >/dev/null
fi
size() { podman image inspect --format '{{.Size}}' "$1" | awk '{printf "%.0f MB", $1 / 1e6}'; }
say "built $IMAGE ($(size "$IMAGE")) and $ROUTER_IMAGE ($(size "$ROUTER_IMAGE")) in $(( $(date +%s) - start )) s"
[ "$(podman image inspect --format '{{.Config.User}}' "$IMAGE")" = 10001 ] || fail "the image does not run as its non-root user"

# --- a run's secrets and config ----------------------------------------------------------
secrets="$STATE/secrets"
rm -rf "$secrets" "$STATE/config" "$STATE/logs"
bash deploy/make_secrets.sh "$secrets" >/dev/null
helper config "$STATE/config" --steps "$STEPS"
chmod -R a+rX "$STATE/config"
mkdir -p "$STATE/logs" "$STATE/models"

# Every role's container log says it was alive; the learner's that it reached the budget.
check_logs() {  # PREFIX: logs are $STATE/logs/PREFIX-<role>.log
    local p="$1"
    grep -q "gcrl router listening on tls/" "$STATE/logs/$p-router.log" && grep -q "sessions connected" "$STATE/logs/$p-router.log" \
        && ok "$p: router alive (listening on TLS, $(grep -o '[0-9]* sessions connected' "$STATE/logs/$p-router.log" | sort -n | tail -1))" \
        || fail "$p: router not seen alive"
    grep -q "learner up" "$STATE/logs/$p-learner.log" && grep -q "told every role of run .* to stop" "$STATE/logs/$p-learner.log" \
        && ok "$p: learner alive, $(grep -c ' update [0-9]* (v' "$STATE/logs/$p-learner.log") updates, trained to budget: $(grep -o 'update [0-9]* (v[0-9]*): [0-9]* steps trained' "$STATE/logs/$p-learner.log" | tail -1)" \
        || fail "$p: learner did not train to its budget"
    grep -q "serving" "$STATE/logs/$p-detector.log" && ok "$p: detector alive ($(grep -o "detector '[^']*' serving.*" "$STATE/logs/$p-detector.log" | head -1))" \
        || fail "$p: detector not seen serving"
    for a in actor0 actor1; do
        grep -q "collecting with policy version" "$STATE/logs/$p-$a.log" \
            && ok "$p: $a alive (last: $(grep -o 'collecting with policy version [0-9]*' "$STATE/logs/$p-$a.log" | tail -1))" \
            || fail "$p: $a not seen collecting"
    done
}

# Until the learner has trained once (every role is up then), at most 5 minutes.
wait_for_learner() {
    for _ in $(seq 150); do podman logs "$1" 2>&1 | grep -q "update 1 (v" && return 0; sleep 2; done
}

# The password: in no process's command line (now, while the roles run) and no container's spec.
check_running_leaks() {
    local p="$1"
    # grep reads the password from its file: on grep's own command line it would find itself
    ps -eo args= > "$STATE/logs/$p-ps.txt"
    if grep -F -q -f "$secrets/zenoh_password" "$STATE/logs/$p-ps.txt"; then fail "$p: the password is on a command line"; else ok "$p: password on no command line ($(ps -e --no-headers | wc -l) processes)"; fi
    local ids; ids="$(podman ps -aq)"
    [ -n "$ids" ] && podman inspect $ids > "$STATE/logs/$p-inspect.json"
    if grep -F -q -f "$secrets/zenoh_password" "$STATE/logs/$p-inspect.json"; then fail "$p: the password is in a container's spec"; else ok "$p: password in no container spec ($(echo $ids | wc -w) containers)"; fi
}

# The archive: copied out of the volume(s), opened with the stock mcap reader and gcrl inspect.
check_archive() {
    local p="$1"; shift
    rm -rf "$STATE/archive-$p"; mkdir -p "$STATE/archive-$p"
    for v in "$@"; do
        local m; m="$(podman volume inspect --format '{{.Mountpoint}}' "$v")"
        # one directory, as a user gathers them: each actor's files are named by its id
        if [ -d "$m/multihost/rollouts" ]; then cp "$m/multihost/rollouts/"*.mcap "$STATE/archive-$p/" || true; fi
    done
    helper archive "$STATE/archive-$p" > "$STATE/logs/$p-archive.txt" 2>&1 \
        && ok "$p: archive readable: $(grep -c readable "$STATE/logs/$p-archive.txt") files ($(awk '{s+=$3} END {print s}' "$STATE/logs/$p-archive.txt") messages) open with mcap's reader" \
        || { cat "$STATE/logs/$p-archive.txt"; fail "$p: archive not readable"; }
    podman run --rm -v "$STATE/archive-$p:/archive:ro" "$IMAGE" inspect /archive > "$STATE/logs/$p-inspect.txt" 2>&1 \
        && ok "$p: gcrl inspect on the gathered archives: ok ($(grep -ci episode "$STATE/logs/$p-inspect.txt") lines on episodes)" \
        || { tail -5 "$STATE/logs/$p-inspect.txt"; fail "$p: gcrl inspect failed"; }
}

check_file_leaks() {
    local p="$1"; shift
    helper leaks "$secrets/zenoh_password" deploy "$STATE/config" "$STATE/logs" "$@" > "$STATE/logs/$p-leaks.txt" \
        && ok "$p: $(cat "$STATE/logs/$p-leaks.txt")" || fail "$p: $(cat "$STATE/logs/$p-leaks.txt")"
}

# --- compose -----------------------------------------------------------------------------
compose_check() {
    local compose=("$TOOLS/podman-compose" -p "$PROJECT" -f deploy/compose.yaml)
    export GCRL_IMAGE="$IMAGE" GCRL_ROUTER_IMAGE="$ROUTER_IMAGE" GCRL_CONFIG_DIR="$STATE/config" \
        GCRL_SECRETS_DIR="$secrets" GCRL_MODELS_DIR="$STATE/models"
    "${compose[@]}" down -v >/dev/null 2>&1 || true
    say "compose: up"
    local up; up=$(date +%s)
    "${NICE[@]}" "${compose[@]}" up -d > "$STATE/logs/compose-up.log" 2>&1 || { cat "$STATE/logs/compose-up.log"; fail "compose: up failed"; }
    wait_for_learner "${PROJECT}_learner_1"
    check_running_leaks compose
    local code
    code=$(timeout 900 podman wait "${PROJECT}_learner_1" 2>/dev/null || echo timeout)
    say "compose: learner exited ($code) $(( $(date +%s) - up )) s after up"
    [ "$code" = 0 ] || fail "compose: learner exit status $code"
    for s in detector actor0 actor1; do
        code=$(timeout 120 podman wait "${PROJECT}_${s}_1" 2>/dev/null || echo timeout)
        [ "$code" = 0 ] && ok "compose: $s exited 0" || fail "compose: $s exit status $code"
    done
    for s in router learner detector actor0 actor1; do
        local c="${PROJECT}_${s}_1"; [ "$s" = router ] && c="${PROJECT}_gcrl-router_1"
        podman logs "$c" > "$STATE/logs/compose-$s.log" 2>&1 || true
    done
    check_logs compose
    check_archive compose "${PROJECT}_gcrl-runs"
    local volume; volume="$(podman volume inspect --format '{{.Mountpoint}}' "${PROJECT}_gcrl-runs")"
    check_file_leaks compose "$volume"
    "${compose[@]}" down -v > "$STATE/logs/compose-down.log" 2>&1 || fail "compose: down failed"
    [ -z "$(podman ps -aq --filter "label=io.podman.compose.project=$PROJECT")" ] && ok "compose: torn down" || fail "compose: containers left"
}

# --- podman kube play ----------------------------------------------------------------------
kube_down() {
    for f in 30-actors 20-learner-detector 10-router 00-config; do
        [ -f "$STATE/kube/$f.yaml" ] && podman kube down "$STATE/kube/$f.yaml" >/dev/null 2>&1 || true
    done
    podman secret rm gcrl-secrets >/dev/null 2>&1 || true
    for v in gcrl-runs gcrl-models rollouts-gcrl-actor-0 rollouts-gcrl-actor-1; do podman volume rm -f "$v" >/dev/null 2>&1 || true; done
    podman network rm -f "$PROJECT" >/dev/null 2>&1 || true
}

kube_check() {
    rm -rf "$STATE/kube"
    helper kube "$STATE/kube" --secrets "$secrets" --config "$STATE/config" --image "$IMAGE" --router-image "$ROUTER_IMAGE"
    kube_down
    podman network create "$PROJECT" >/dev/null
    podman secret create gcrl-secrets "$STATE/kube/secret.yaml" >/dev/null
    local play=(podman kube play --network "$PROJECT" --configmap "$STATE/kube/configmap.yaml")
    say "kube: play"
    local up; up=$(date +%s)
    "${play[@]}" "$STATE/kube/00-config.yaml" > "$STATE/logs/kube-play.log" 2>&1 || { cat "$STATE/logs/kube-play.log"; fail "kube: config failed"; kube_down; return; }
    "${play[@]}" "$STATE/kube/10-router.yaml" >> "$STATE/logs/kube-play.log" 2>&1 || { cat "$STATE/logs/kube-play.log"; fail "kube: router failed"; kube_down; return; }
    local ip; ip="$(podman inspect --format "{{(index .NetworkSettings.Networks \"$PROJECT\").IPAddress}}" gcrl-router-pod-0-router)"
    helper hosts "$STATE/kube/20-learner-detector.yaml" "$STATE/kube/30-actors.yaml" --router-ip "$ip"
    "${NICE[@]}" "${play[@]}" "$STATE/kube/20-learner-detector.yaml" >> "$STATE/logs/kube-play.log" 2>&1 || { cat "$STATE/logs/kube-play.log"; fail "kube: learner-detector failed"; kube_down; return; }
    "${NICE[@]}" "${play[@]}" "$STATE/kube/30-actors.yaml" >> "$STATE/logs/kube-play.log" 2>&1 || { cat "$STATE/logs/kube-play.log"; fail "kube: actors failed"; kube_down; return; }
    wait_for_learner gcrl-learner-pod-0-learner
    check_running_leaks kube
    local code
    code=$(timeout 900 podman wait gcrl-learner-pod-0-learner 2>/dev/null || echo timeout)
    say "kube: learner exited ($code) $(( $(date +%s) - up )) s after play"
    [ "$code" = 0 ] || fail "kube: learner exit status $code"
    for c in gcrl-learner-pod-0-detector gcrl-actor-0-actor gcrl-actor-1-actor; do
        code=$(timeout 120 podman wait "$c" 2>/dev/null || echo timeout)
        [ "$code" = 0 ] && ok "kube: $c exited 0" || fail "kube: $c exit status $code"
    done
    podman logs gcrl-router-pod-0-router > "$STATE/logs/kube-router.log" 2>&1 || true
    podman logs gcrl-learner-pod-0-learner > "$STATE/logs/kube-learner.log" 2>&1 || true
    podman logs gcrl-learner-pod-0-detector > "$STATE/logs/kube-detector.log" 2>&1 || true
    podman logs gcrl-actor-0-actor > "$STATE/logs/kube-actor0.log" 2>&1 || true
    podman logs gcrl-actor-1-actor > "$STATE/logs/kube-actor1.log" 2>&1 || true
    check_logs kube
    check_archive kube rollouts-gcrl-actor-0 rollouts-gcrl-actor-1
    check_file_leaks kube "$(podman volume inspect --format '{{.Mountpoint}}' gcrl-runs)" "$STATE/kube"/[0-9]*.yaml
    kube_down
    [ -z "$(podman pod ps -q)" ] && ok "kube: torn down" || fail "kube: pods left"
}

case "$what" in
    all) compose_check; kube_check ;;
    compose) compose_check ;;
    kube) kube_check ;;
    *) echo "container_check.sh: all, compose or kube, not '$what'" >&2; exit 2 ;;
esac
say "logs in $STATE/logs; $(( $(date +%s) - t0 )) s in all"
echo "container_check: $passes passed, $failures failed"
[ "$failures" -eq 0 ]
