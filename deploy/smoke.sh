#!/usr/bin/env bash
# Smoke test of the oilpipe image with podman, on a machine with no Docker engine and no
# container registry:
#   1. a local base image equal in use to python:3.11-slim-bookworm, made with debootstrap
#      from Debian's mirror and imported as localhost/oilpipe-base:bookworm (kept: a second
#      run skips this step);
#   2. `podman build` of the repository's Dockerfile on that base (layers cached);
#   3. the plant (and the controller, when the image has that subcommand) in containers
#      that share one network namespace with loopback only: nothing is published on the host
#      and nothing but 127.0.0.1 is ever addressed;
#   4. checks: the containers run, the plant answers Modbus TCP on 5020, the controller's
#      health endpoint answers, the processes run as uid 10001, the image has its
#      HEALTHCHECK, no build tools and no baked-in config; then a summary.
# Containers are removed on exit, whatever happens. Exit status 0 only when every check passed.
#
#   bash deploy/smoke.sh              # needs root and podman, runc, debootstrap (installs them
#                                     # with apt-get when missing)
# Environment (all optional):
#   OILPIPE_SMOKE_REBUILD_BASE=1      rebuild the base image even when it exists
#   OILPIPE_SMOKE_REQUIRE_CONTROLLER=1  fail, instead of skipping, when the image has no
#                                     `controller` subcommand
#   OILPIPE_SMOKE_LOG_DIR=DIR         build and container logs (default out/smoke)
#   DEBIAN_MIRROR=URL                 mirror for debootstrap (default http://deb.debian.org/debian)
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
readonly REPO
readonly VERSION="0.1.0"
readonly IMAGE="localhost/oilpipe:${VERSION}"
readonly BASE_IMAGE="localhost/oilpipe-base:bookworm"
readonly BUILD_STAGE_IMAGE="localhost/oilpipe-build:${VERSION}"
readonly SUITE="bookworm"
readonly MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
readonly HOST_CA_BUNDLE="/etc/ssl/certs/ca-certificates.crt"
readonly PLANT="oilpipe-smoke-plant"
readonly CONTROLLER="oilpipe-smoke-controller"
readonly LOG_DIR="${OILPIPE_SMOKE_LOG_DIR:-${REPO}/out/smoke}"
readonly MODBUS_PORT=5020
readonly HEALTH_URL="http://127.0.0.1:9108/health"

WORK_DIR=""
ROOTFS=""
FAILED=0
declare -a SUMMARY=()

log() { printf '[smoke %s] %s\n' "$(date +%H:%M:%S)" "$*"; }
pass() { SUMMARY+=("PASS  $*"); log "PASS $*"; }
skip() { SUMMARY+=("SKIP  $*"); log "SKIP $*"; }
info() { SUMMARY+=("INFO  $*"); log "INFO $*"; }
fail() { SUMMARY+=("FAIL  $*"); log "FAIL $*"; FAILED=1; }
die() { log "ERROR $*"; exit 1; }

# --- podman, configured for this environment -------------------------------------------
# runc (crun fails here), cgroups through cgroupfs (no systemd), and nofile and nproc ulimits
# below the machine's hard limits (podman's defaults are refused: "error setting rlimit").
# The config lives in a temporary CONTAINERS_CONF, so the machine's global configuration is
# left alone; the run commands repeat the ulimits, for clarity.
STORAGE_OPTS=()
pm() { podman --runtime runc --cgroup-manager cgroupfs "${STORAGE_OPTS[@]}" "$@"; }

remove_containers() {
    local name
    for name in "$CONTROLLER" "$PLANT"; do
        if pm container exists "$name" 2>/dev/null; then
            pm logs "$name" >"${LOG_DIR}/${name}.log" 2>&1 || true
            pm rm --force --volumes --time 5 "$name" >/dev/null 2>&1 || true
        fi
    done
}

unmount_under() {  # unmount everything below a directory, deepest first
    local dir="$1" mnt
    [[ -n "$dir" && -d "$dir" ]] || return 0
    while read -r mnt; do
        umount -l "$mnt" 2>/dev/null || true
    done < <(awk -v d="$dir" '$2 == d || index($2, d "/") == 1 { print $2 }' /proc/self/mounts | sort -r)
}

cleanup() {
    local rc=$?
    set +e
    remove_containers
    if [[ -n "$ROOTFS" && -d "$ROOTFS" ]]; then
        unmount_under "$ROOTFS"
        rm -rf --one-file-system "$ROOTFS"
    fi
    [[ -n "$WORK_DIR" && -d "$WORK_DIR" ]] && rm -rf "$WORK_DIR"
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

elapsed() { printf '%ds' "$(( $(date +%s) - $1 ))"; }

# --- 0. prerequisites --------------------------------------------------------------------
[[ "$(id -u)" -eq 0 ]] || die "run as root (podman build and debootstrap need it here)"
missing=()
for tool in podman runc debootstrap; do
    command -v "$tool" >/dev/null 2>&1 || missing+=("$tool")
done
if ((${#missing[@]})); then
    log "installing ${missing[*]} from Debian's packages"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman runc debootstrap >/dev/null
fi
[[ -r "$HOST_CA_BUNDLE" ]] || die "no CA bundle at ${HOST_CA_BUNDLE}"
mkdir -p "$LOG_DIR"
WORK_DIR="$(mktemp -d /tmp/oilpipe-smoke.XXXXXX)"
cat >"${WORK_DIR}/containers.conf" <<'EOF'
[containers]
default_ulimits = ["nofile=4096:4096", "nproc=4096:4096"]
[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
EOF
export CONTAINERS_CONF="${WORK_DIR}/containers.conf"
if ! pm info >/dev/null 2>"${LOG_DIR}/podman-info.log"; then
    # overlay unusable (e.g. on an overlay root): fall back to vfs in a store of its own
    STORAGE_OPTS=(--storage-driver vfs --root /var/lib/containers/storage-vfs)
    pm info >/dev/null 2>>"${LOG_DIR}/podman-info.log" || die "podman does not work: see ${LOG_DIR}/podman-info.log"
fi
log "podman $(pm version --format '{{.Client.Version}}'), runtime runc, cgroupfs, storage $(pm info --format '{{.Store.GraphDriverName}}')"
remove_containers  # leftovers of an interrupted run

# --- 1. the base image -------------------------------------------------------------------
t0=$(date +%s)
if [[ "${OILPIPE_SMOKE_REBUILD_BASE:-0}" != 1 ]] && pm image exists "$BASE_IMAGE"; then
    log "base ${BASE_IMAGE}: present, not rebuilt"
    BASE_TIME="cached"
else
    log "base ${BASE_IMAGE}: debootstrap ${SUITE} (minbase) from ${MIRROR}"
    ROOTFS="$(mktemp -d /var/tmp/oilpipe-smoke-rootfs.XXXXXX)"
    if ! debootstrap --variant=minbase \
        --include=python3,python3-pip,python3-venv,ca-certificates \
        --keyring=/usr/share/keyrings/debian-archive-keyring.gpg \
        "$SUITE" "$ROOTFS" "$MIRROR" >"${LOG_DIR}/debootstrap.log" 2>&1; then
        tail -n 20 "${LOG_DIR}/debootstrap.log" >&2
        die "debootstrap failed: see ${LOG_DIR}/debootstrap.log"
    fi
    unmount_under "$ROOTFS"
    # What python:3.11-slim-bookworm gives a Dockerfile: `python`, and a `pip install` that
    # installs into the system (the official image has no EXTERNALLY-MANAGED marker).
    ln -sf python3 "${ROOTFS}/usr/bin/python"
    rm -f "${ROOTFS}"/usr/lib/python3.*/EXTERNALLY-MANAGED
    # The build reaches the package index only through this machine's CA certificates.
    install -m 0644 "$HOST_CA_BUNDLE" "${ROOTFS}/etc/ssl/certs/ca-certificates.crt"
    printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' >"${ROOTFS}/etc/pip.conf"
    # slim: no package caches, manuals or translations (the licences in /usr/share/doc stay)
    rm -rf "${ROOTFS}"/var/cache/apt/archives/*.deb "${ROOTFS}"/var/lib/apt/lists/* \
        "${ROOTFS}"/var/log/*.log "${ROOTFS}"/var/cache/debconf/*-old \
        "${ROOTFS}"/usr/share/man/* "${ROOTFS}"/usr/share/info/*
    find "${ROOTFS}/usr/share/locale" -mindepth 1 -maxdepth 1 ! -name locale.alias -exec rm -rf {} +
    find "${ROOTFS}/usr/share/doc" -mindepth 1 ! -type d ! -name copyright -delete
    find "${ROOTFS}/usr/share/doc" -mindepth 1 -type d -empty -delete
    tar --numeric-owner -C "$ROOTFS" -c . | pm import --quiet \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV LANG=C.UTF-8' \
        --change 'CMD ["python3"]' \
        --message "oilpipe smoke base: debootstrap ${SUITE} minbase + python3" \
        - "$BASE_IMAGE" >/dev/null
    rm -rf --one-file-system "$ROOTFS"
    ROOTFS=""
    BASE_TIME="$(elapsed "$t0")"
    log "base ${BASE_IMAGE}: imported in ${BASE_TIME}"
fi
base_python="$(pm run --rm --pull=never --network none "$BASE_IMAGE" python --version 2>&1)" \
    || die "the base image does not run: ${base_python}"
log "base: ${base_python}, $(pm image inspect --format '{{.Size}}' "$BASE_IMAGE" | awk '{ printf "%.0f MB", $1 / 1e6 }')"

# --- 2. the image ------------------------------------------------------------------------
# --format docker keeps the HEALTHCHECK (the OCI format has no field for it). The build stage's
# image is tagged too, so that the images a rebuild supersedes can be removed by id (with their
# untagged layers) and the store does not grow run after run; the layer cache stays.
t0=$(date +%s)
old_ids=()
for ref in "$IMAGE" "$BUILD_STAGE_IMAGE"; do
    old_ids+=("$(pm image inspect --format '{{.Id}}' "$ref" 2>/dev/null || true)")
done
build=(pm build --isolation=chroot --format docker --layers --pull=never
    --build-arg "PYTHON_IMAGE=${BASE_IMAGE}" -f "${REPO}/Dockerfile")
log "build ${IMAGE} from Dockerfile (log: ${LOG_DIR}/build.log)"
if ! "${build[@]}" -t "$IMAGE" "$REPO" >"${LOG_DIR}/build.log" 2>&1; then
    tail -n 30 "${LOG_DIR}/build.log" >&2
    die "podman build failed: see ${LOG_DIR}/build.log"
fi
# the build stage's image: the last "--> ID" line before the final stage's first step
stage_id="$(awk '/^\[2\/2\] STEP/ { print id; exit } /^--> [0-9a-f]+$/ { id = $2 }' "${LOG_DIR}/build.log")"
if [[ -n "$stage_id" ]]; then pm tag "$stage_id" "$BUILD_STAGE_IMAGE" || true; fi
BUILD_TIME="$(elapsed "$t0")"
grep -E '^Successfully (built|tagged)' "${LOG_DIR}/build.log" | sed 's/^/    /' || true
cached="$(grep -c '^--> Using cache' "${LOG_DIR}/build.log" || true)"
for old in "${old_ids[@]}"; do
    [[ -n "$old" ]] || continue
    if [[ "$old" != "$(pm image inspect --format '{{.Id}}' "$IMAGE")" \
        && "$old" != "$(pm image inspect --format '{{.Id}}' "$BUILD_STAGE_IMAGE")" ]]; then
        pm rmi "$old" >/dev/null 2>&1 || true  # superseded; kept if a container still uses it
    fi
done
log "build: done in ${BUILD_TIME} (${cached} steps from the layer cache)"

# --- 3. image checks ---------------------------------------------------------------------
t_run=$(date +%s)
user="$(pm image inspect --format '{{.Config.User}}' "$IMAGE")"
if [[ "$user" == "10001:10001" ]]; then pass "image USER is ${user}"; else fail "image USER is '${user}', not 10001:10001"; fi
health="$(pm image inspect --format '{{if .HealthCheck}}{{json .HealthCheck.Test}}{{end}}' "$IMAGE")"
if [[ "$health" == *"9108/health"* ]]; then pass "image HEALTHCHECK probes ${HEALTH_URL}"; else fail "image HEALTHCHECK missing or not on /health: '${health}'"; fi
# the same command without its leading "CMD", the form `podman run --health-cmd` takes
health_cmd="$(pm image inspect --format '{{if .HealthCheck}}{{json (slice .HealthCheck.Test 1)}}{{end}}' "$IMAGE")"
size_mb="$(pm image inspect --format '{{.Size}}' "$IMAGE" | awk '{ printf "%.0f", $1 / 1e6 }')"
layers="$(pm image inspect --format '{{len .RootFS.Layers}}' "$IMAGE")"
# Inside the image: uid, gid, build tools found, entries in /etc/oilpipe, /wheels, subcommands.
# shellcheck disable=SC2016 # expanded by the container's shell
probe_sh='id -u; id -g
for t in gcc cc g++ make; do command -v "$t" || true; done | tr "\n" " "; echo
ls -A /etc/oilpipe | wc -l
if test -e /wheels; then echo wheels; else echo no-wheels; fi
oilpipe --help | sed -n "s/.*{\(.*\)}.*/\1/p" | head -n 1'
inside="$(pm run --rm --pull=never --no-healthcheck --network none --entrypoint /bin/sh "$IMAGE" -c "$probe_sh")"
mapfile -t inside_lines <<<"$inside"
if [[ "${inside_lines[0]}:${inside_lines[1]}" == "10001:10001" ]]; then pass "a container runs as uid 10001, gid 10001"; else fail "a container runs as uid ${inside_lines[0]}, gid ${inside_lines[1]}"; fi
if [[ -z "${inside_lines[2]// /}" ]]; then pass "no compiler or make in the image (${size_mb} MB, ${layers} layers)"; else fail "build tools in the image: ${inside_lines[2]}"; fi
if [[ "${inside_lines[3]}" == 0 && "${inside_lines[4]}" == no-wheels ]]; then pass "no config baked in (/etc/oilpipe empty), no /wheels left"; else fail "/etc/oilpipe has ${inside_lines[3]} entries; ${inside_lines[4]}"; fi
COMMANDS="${inside_lines[5]:-}"
log "oilpipe subcommands in the image: ${COMMANDS}"

# --- 4. plant and controller -------------------------------------------------------------
# The plant gets a network namespace of its own with loopback only (--network none); the
# controller and the probes join it, so "127.0.0.1:5020" is the plant for all of them and no
# port is opened on the host.
common=(--pull=never --read-only --tmpfs /tmp --cap-drop ALL --security-opt no-new-privileges
    --ulimit nofile=4096:4096 --ulimit nproc=4096:4096 -e OILPIPE_CONFIG_DIR=/etc/oilpipe -v "${REPO}/config:/etc/oilpipe:ro")
log "run ${PLANT}: oilpipe plant --host 0.0.0.0 --port ${MODBUS_PORT} --scenario paper --time-scale 1"
pm run -d --name "$PLANT" --network none "${common[@]}" \
    --health-cmd '["python", "-c", "import socket; socket.create_connection((\"127.0.0.1\", 5020), 2).close()"]' \
    --health-interval disable --health-retries 3 --health-timeout 3s \
    "$IMAGE" plant --host 0.0.0.0 --port "$MODBUS_PORT" --scenario paper --time-scale 1 >/dev/null

in_netns() {  # a throwaway container in the plant's network namespace
    pm run --rm --pull=never --no-healthcheck --network "container:${PLANT}" --read-only --cap-drop ALL \
        --security-opt no-new-privileges -v "${REPO}/deploy/smoke:/smoke:ro" --entrypoint python "$IMAGE" "$@"
}

plant_ok=0
for _ in $(seq 1 30); do
    state="$(pm inspect --format '{{.State.Status}}' "$PLANT" 2>/dev/null || echo gone)"
    [[ "$state" == running ]] || break
    if pm healthcheck run "$PLANT" >/dev/null 2>&1; then plant_ok=1; break; fi
    sleep 1
done
if ((plant_ok)); then
    pass "plant container running, healthy (TCP 127.0.0.1:${MODBUS_PORT} in its namespace)"
    if out="$(in_netns /smoke/modbus_probe.py 127.0.0.1 "$MODBUS_PORT" 2>&1)"; then
        pass "plant answers Modbus TCP: ${out}"
    else
        fail "plant Modbus read: ${out}"
    fi
    plant_user="$(pm exec "$PLANT" id -u):$(pm exec "$PLANT" id -g)"
    if [[ "$plant_user" == 10001:10001 ]]; then pass "plant process runs as ${plant_user}"; else fail "plant process runs as ${plant_user}"; fi
else
    fail "plant did not come up (state: ${state}); last log lines:"
    pm logs --tail 20 "$PLANT" 2>&1 | sed 's/^/    /' || true
fi

if [[ ",${COMMANDS}," != *",controller,"* ]]; then
    if [[ "${OILPIPE_SMOKE_REQUIRE_CONTROLLER:-0}" == 1 ]]; then
        fail "controller: the image has no \`controller\` subcommand (commands: ${COMMANDS})"
    else
        skip "controller: the image has no \`controller\` subcommand yet (commands: ${COMMANDS}); its health endpoint was not checked"
    fi
elif ((plant_ok)); then
    # The controller's CLI is young: pass each override only when its --help lists the option.
    # Plant at 127.0.0.1:5020 (shared namespace), health on 9108 (the image's HEALTHCHECK and the
    # manifests), historian and warm-restart state on the data volume (the root is read-only).
    ctl_help="$(pm run --rm --pull=never --no-healthcheck --network none "$IMAGE" controller --help 2>&1 || true)"
    has_opt() { grep -q -- "$1[ =]" <<<"$ctl_help"; }
    ctl_args=(controller --config /etc/oilpipe/service.toml)
    if has_opt --plant-host; then
        ctl_args+=(--plant-host 127.0.0.1 --plant-port "$MODBUS_PORT")
    elif has_opt --host; then
        ctl_args+=(--host 127.0.0.1 --port "$MODBUS_PORT")
    fi
    if has_opt --metrics-port; then ctl_args+=(--metrics-port 9108); fi
    if has_opt --historian; then ctl_args+=(--historian /var/lib/oilpipe/data/historian.sqlite); fi
    if has_opt --state; then ctl_args+=(--state /var/lib/oilpipe/data/controller-state.json); fi
    log "run ${CONTROLLER}: oilpipe ${ctl_args[*]}"
    # the image's own HEALTHCHECK command, run on demand (no systemd here for podman's timers)
    pm run -d --name "$CONTROLLER" --network "container:${PLANT}" "${common[@]}" \
        --health-cmd "$health_cmd" --health-interval disable --health-retries 3 --health-timeout 3s \
        "$IMAGE" "${ctl_args[@]}" >/dev/null
    ctl_ok=0
    for _ in $(seq 1 60); do
        state="$(pm inspect --format '{{.State.Status}}' "$CONTROLLER" 2>/dev/null || echo gone)"
        [[ "$state" == running ]] || break
        if pm healthcheck run "$CONTROLLER" >/dev/null 2>&1; then ctl_ok=1; break; fi
        sleep 1
    done
    if ((ctl_ok)); then
        pass "controller container running, image HEALTHCHECK healthy"
        # /health and /readyz must answer 200 (ready: the controller's Modbus link to the plant
        # is up and its cycles are healthy); /ready (what the Kubernetes manifest probes) and
        # /metrics are reported.
        probe_rc=0
        out="$(in_netns /smoke/http_probe.py "${HEALTH_URL%/health}" /health /readyz '?/ready' '?/metrics' 2>&1)" || probe_rc=$?
        while IFS= read -r line; do
            if [[ "$line" == *"(informational)"* ]]; then info "controller ${line}"
            elif [[ "$line" == GET*" -> 200"* ]]; then pass "controller ${line}"
            else fail "controller ${line}"; fi
        done <<<"$out"
        if ((probe_rc)); then fail "controller health probe exited ${probe_rc}"; fi
        # the loop closed: the controller's writes reach the plant (its heartbeat register moves)
        if out="$(in_netns /smoke/modbus_probe.py 127.0.0.1 "$MODBUS_PORT" --heartbeat 2>&1)"; then
            pass "plant sees the controller: ${out##*$'\n'}"
        else
            fail "plant does not see the controller: ${out//$'\n'/; }"
        fi
        ctl_user="$(pm exec "$CONTROLLER" id -u):$(pm exec "$CONTROLLER" id -g)"
        if [[ "$ctl_user" == 10001:10001 ]]; then pass "controller process runs as ${ctl_user}"; else fail "controller process runs as ${ctl_user}"; fi
    else
        fail "controller did not become healthy (state: ${state}); last log lines:"
        pm logs --tail 20 "$CONTROLLER" 2>&1 | sed 's/^/    /' || true
    fi
else
    fail "controller: not started, the plant is not up"
fi

# both still up at the end (nothing crashed while being probed)
for name in "$PLANT" "$CONTROLLER"; do
    pm container exists "$name" || continue
    state="$(pm inspect --format '{{.State.Status}}' "$name")"
    if [[ "$state" == running ]]; then pass "${name} still running after the checks"; else fail "${name} is ${state} after the checks"; fi
done
RUN_TIME="$(elapsed "$t_run")"

# --- summary -------------------------------------------------------------------------------
remove_containers
echo
echo "== oilpipe smoke test: ${IMAGE} on ${BASE_IMAGE} =="
printf '  %s\n' "${SUMMARY[@]}"
echo "  timings: base ${BASE_TIME}, image build ${BUILD_TIME}, run + checks ${RUN_TIME}"
echo "  logs: ${LOG_DIR}"
if ((FAILED)); then
    echo "== RESULT: FAIL =="
    exit 1
fi
echo "== RESULT: PASS =="
