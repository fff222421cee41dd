#!/usr/bin/env bash
# Install the headless OpenGL stack used as a test reference: libglvnd's EGL/GL/OpenGL dispatch
# libraries plus Mesa's EGL driver and llvmpipe (software rasterizer, no GPU, no X server).
# Idempotent: does nothing when the libraries are already there. Never fails the build: when it
# cannot install (not root, no apt-get, no network) it prints why and exits 0; the GL tests then
# skip locally and fail under CI=true.
set -u

# Packages (Debian/Ubuntu names) and the library each one provides.
#   libegl1         libEGL.so.1       (glvnd EGL; moderngl's EGL backend and PyOpenGL load it)
#   libegl-mesa0    libEGL_mesa.so.0  (Mesa's EGL vendor library; pulls libgbm1)
#   libgl1-mesa-dri swrast_dri.so / libgallium (llvmpipe itself)
#   libgbm1         libgbm.so.1
#   libgl1          libGL.so.1        (moderngl's EGL backend resolves GL through find_library("GL"))
#   libopengl0      libOpenGL.so.0    (PyOpenGL's EGL platform loads GL functions from it)
PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libgl1 libopengl0"

missing=""
have_lib() { ldconfig -p 2>/dev/null | grep -q "[[:space:]]$1 "; }
for lib in libEGL.so.1 libEGL_mesa.so.0 libgbm.so.1 libGL.so.1 libOpenGL.so.0; do
    have_lib "$lib" || missing="$missing $lib"
done
have_llvmpipe=""
for dir in /usr/lib/*-linux-gnu /usr/lib64 /usr/lib; do
    if [ -e "$dir/dri/swrast_dri.so" ] || ls "$dir"/libgallium-*.so >/dev/null 2>&1; then
        have_llvmpipe=yes
        break
    fi
done
[ -n "$have_llvmpipe" ] || missing="$missing llvmpipe(swrast_dri.so)"

if [ -z "$missing" ]; then
    echo "install-gl: GL stack present (libEGL, Mesa EGL, llvmpipe, libGL, libOpenGL), nothing to do"
    exit 0
fi
if [ "$(id -u)" != "0" ]; then
    echo "install-gl: missing:$missing; not root, so not installing (as root: apt-get install $PACKAGES); GL reference tests will skip (fail under CI=true)"
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-gl: missing:$missing; no apt-get on this system, not installing; GL reference tests will skip (fail under CI=true)"
    exit 0
fi
log="$(mktemp)"
if { apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $PACKAGES; } >"$log" 2>&1; then
    echo "install-gl: installed $PACKAGES (were missing:$missing)"
else
    echo "install-gl: apt-get failed (missing:$missing); last lines of its log:"
    tail -n 5 "$log"
fi
rm -f "$log"
exit 0
