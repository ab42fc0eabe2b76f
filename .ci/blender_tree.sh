#!/usr/bin/env bash
# Build (or reuse) a Debian 13 chroot with the real Blender binary (4.3, Python 3.13, numpy 2)
# and run the Blender tests of this checkout inside it.
#
#   .ci/blender_tree.sh            build the tree if missing, then run tests/blender in it
#                                  (background tests, then the windowed UI session under Xvfb)
#   .ci/blender_tree.sh build      only build/refresh the tree
#   TREE=/path .ci/blender_tree.sh override the tree location (default /work/blender-tree)
#   DELS_TEST_ARGS="-k NAME"       select background tests; DELS_NO_UI=1 skips the UI session
set -euo pipefail
TREE=${TREE:-/work/blender-tree}
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
MODE=${1:-test}
# Python packages of the tree (scikit-image: training/synth.py's photo textures, so that the test
# scenes are the same images as under the PyPI bpy module). The marker records this list; a tree
# made with another list gets the packages installed again.
PIP_DEPS="torch opencv-python-headless pycolmap safetensors pytest scikit-image"

build_tree() {
    if [ -x "$TREE/usr/bin/blender" ] && [ "$(cat "$TREE/.dels_deps_ok" 2>/dev/null)" = "$PIP_DEPS" ]; then
        echo "[blender_tree] reusing $TREE"
        return 0
    fi
    if [ ! -x "$TREE/usr/bin/blender" ]; then
        command -v mmdebstrap >/dev/null || { apt-get update -q && apt-get install -y -q mmdebstrap; }
        rm -rf "$TREE"
        echo "[blender_tree] mmdebstrap trixie -> $TREE"
        mmdebstrap --variant=apt --include=blender,python3-pip trixie "$TREE"
    fi
    mkdir -p "$TREE/etc/ssl/certs"
    cp /etc/ssl/certs/ca-certificates.crt "$TREE/etc/ssl/certs/ca-certificates.crt"
    [ -f /etc/pip.conf ] && cp /etc/pip.conf "$TREE/etc/pip.conf"
    cp /etc/resolv.conf "$TREE/etc/resolv.conf" 2>/dev/null || true
    # shellcheck disable=SC2086
    chroot "$TREE" python3 -m pip install -q --break-system-packages $PIP_DEPS
    echo "$PIP_DEPS" > "$TREE/.dels_deps_ok"
}

ensure_ui_packages() {
    # Xvfb + Mesa for the windowed session (modal operators, Esc); optional
    [ -f "$TREE/.dels_ui_ok" ] && return 0
    if chroot "$TREE" sh -c "apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive \
            apt-get install -y -q --no-install-recommends xvfb xauth libgl1-mesa-dri >/dev/null"; then
        touch "$TREE/.dels_ui_ok"
    else
        echo "[blender_tree] could not install Xvfb: the UI session will be skipped"
    fi
}

mount_proc() {
    mountpoint -q "$TREE/proc" || mount -t proc proc "$TREE/proc" || true
    mountpoint -q "$TREE/dev" || mount --bind /dev "$TREE/dev" || true
}

umount_proc() {
    sleep 1   # Xvfb may hold /dev a moment after it exits
    mountpoint -q "$TREE/dev" && { umount "$TREE/dev" || umount -l "$TREE/dev"; } || true
    mountpoint -q "$TREE/proc" && umount "$TREE/proc" || true
}

run_tests() {
    local dst="$TREE/root/checkout"
    rm -rf "$dst"
    mkdir -p "$dst"
    # copy the checkout without caches, build outputs or the venv
    tar -C "$HERE" --exclude=.git --exclude=.venv --exclude=venv --exclude=__pycache__ --exclude='*.pyc' \
        --exclude='*.egg-info' --exclude=./out --exclude=./training/checkpoint \
        --exclude=.pytest_cache --exclude=build --exclude=dist -cf - . | tar -C "$dst" -xf -
    mount_proc
    trap umount_proc EXIT
    chroot "$TREE" /usr/bin/env -i HOME=/root PATH=/usr/local/bin:/usr/bin:/bin \
        LANG=C.UTF-8 DELS_TEST_TMP=/tmp/dels_tests BLENDER_USER_RESOURCES=/tmp/dels_user \
        sh -c "rm -rf /tmp/dels_user; cd /root/checkout && blender -b --factory-startup \
               --python-exit-code 1 --python tests/blender/run_in_blender.py -- ${DELS_TEST_ARGS:-}"
    if [ -z "${DELS_NO_UI:-}" ] && [ -z "${DELS_TEST_ARGS:-}" ] && [ -x "$TREE/usr/bin/xvfb-run" ]; then
        ui_session
    fi
}

ui_session() {
    chroot "$TREE" /usr/bin/env -i HOME=/root PATH=/usr/local/bin:/usr/bin:/bin \
        LANG=C.UTF-8 BLENDER_USER_RESOURCES=/tmp/dels_user_ui \
        sh -c "rm -rf /tmp/dels_user_ui; cd /root/checkout && timeout 600 xvfb-run -a \
               -s '-screen 0 1280x800x24' blender --factory-startup --enable-event-simulate \
               --python tests/blender/ui_session.py"
}

build_tree
ensure_ui_packages
[ "$MODE" = build ] && exit 0
run_tests
