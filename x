#!/usr/bin/env bash
# ./x — rtrl's one-command set-up, build, train and test. Run `./x help`.
#
# Set-up (idempotent, fast once done): the apt packages the live stack builds and tests with
# (installed when run as root, otherwise listed), a venv with torch==2.13.0 cached outside the
# clone in ~/.cache/rtrl (shared by every clone and CI), and .cargo/config.toml pointing cargo
# at that libtorch, so plain `cargo build` / `cargo test` work afterwards. The binaries find
# libtorch through an rpath: nothing needs exporting.
set -euo pipefail
cd "$(dirname "$0")"

TORCH_VERSION=2.13.0
TENSORBOARD_VERSION=2.22.0
CACHE_DIR=${RTRL_CACHE_DIR:-$HOME/.cache/rtrl}
VENV=$CACHE_DIR/venv-torch-$TORCH_VERSION
# What xcap (window capture), enigo/x11rb (keys), minifb (the sim window) and
# bindgen need to build, Xvfb and an EWMH window manager for the live tests, and the NATS
# server of remote training (`rtrl serve` runs it).
APT_PACKAGES=(pkg-config libclang-dev libxcb1-dev libxcb-shm0-dev libxcb-randr0-dev
  libgbm-dev libpipewire-0.3-dev libwayland-dev libegl-dev libxkbcommon-dev
  xvfb xauth openbox x11-utils xdotool fonts-dejavu-core
  gcc-mingw-w64-x86-64 wine64
  nats-server)
# The Windows program: cross-compiled for this target (MinGW links it; ring's C too) and
# tested under Wine.
WINDOWS_TARGET=x86_64-pc-windows-gnu

say() { printf '\033[1m./x:\033[0m %s\n' "$*" >&2; }

setup_apt() {
  local missing=()
  for pkg in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q 'install ok installed' || missing+=("$pkg")
  done
  python3 -c 'import ensurepip, venv' 2>/dev/null || missing+=(python3-venv)
  [ ${#missing[@]} -eq 0 ] && return
  if [ "$(id -u)" -eq 0 ]; then
    say "installing apt packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    say "missing system packages; install them with:"
    say "  sudo apt-get install ${missing[*]}"
    exit 1
  fi
}

setup_torch() {
  if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c \
      "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$TORCH_VERSION')" 2>/dev/null; then
    return
  fi
  say "creating $VENV with torch==$TORCH_VERSION (once; about 1.5 min and 4.7 GB)"
  rm -rf "$VENV"
  mkdir -p "$CACHE_DIR"
  python3 -m venv "$VENV.partial"
  "$VENV.partial/bin/python" -m pip install -q --disable-pip-version-check "torch==$TORCH_VERSION"
  mv "$VENV.partial" "$VENV"
}

# The `tensorboard` package in the same venv: the tests read runs' event files back with it,
# and `./x tensorboard` serves a dashboard of runs/.
setup_tensorboard() {
  "$VENV/bin/python" -c 'import tensorboard' 2>/dev/null && return
  say "installing tensorboard==$TENSORBOARD_VERSION into $VENV (once; about 30 s)"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check "tensorboard==$TENSORBOARD_VERSION"
}

setup_cargo_config() {
  local torch abi
  torch=$("$VENV/bin/python" -c 'import torch, os; print(os.path.dirname(torch.__file__))' 2>/dev/null)
  abi=$("$VENV/bin/python" -c 'import torch; print(int(torch._C._GLIBCXX_USE_CXX11_ABI))' 2>/dev/null)
  mkdir -p .cargo
  local wanted
  wanted=$(cat <<TOML
# Written by ./x setup for this machine (ignored by git; ./x setup writes it again).
# The libtorch of the cached torch==$TORCH_VERSION venv, as LIBTORCH_USE_PYTORCH=1 would find it.
[env]
LIBTORCH = "$torch"
LIBTORCH_CXX11_ABI = "$abi"
# The venv's Python (with tensorboard): the tests that read event files back run it.
RTRL_PYTHON = "$VENV/bin/python"
# The Python package's extension (python/): built against this Python, as an extension
# module (libpython is the importer's, never linked), by cargo as by maturin.
PYO3_PYTHON = "$VENV/bin/python"
PYO3_BUILD_EXTENSION_MODULE = "1"
TOML
)
  [ -f .cargo/config.toml ] && [ "$(cat .cargo/config.toml)" = "$wanted" ] && return
  printf '%s\n' "$wanted" > .cargo/config.toml
  say "wrote .cargo/config.toml (LIBTORCH=$torch)"
}

setup_windows_target() {
  rustup target list --installed 2>/dev/null | grep -qx "$WINDOWS_TARGET" && return
  say "adding the Rust target $WINDOWS_TARGET (the Windows program)"
  rustup target add "$WINDOWS_TARGET"
}

setup() {
  command -v cargo >/dev/null || { say "cargo not found: install Rust with rustup first"; exit 1; }
  setup_apt
  setup_windows_target
  setup_torch
  setup_tensorboard
  setup_cargo_config
}

# Starts Xvfb and openbox on a free display unless one is already there; stops them (by PID)
# when this script exits.
ensure_display() {
  unset WAYLAND_DISPLAY XDG_SESSION_TYPE
  [ -n "${DISPLAY:-}" ] && return
  local n=99
  while [ -e "/tmp/.X11-unix/X$n" ] || [ -e "/tmp/.X$n-lock" ]; do n=$((n + 1)); done
  Xvfb ":$n" -screen 0 1280x1024x24 -nolisten tcp >/dev/null 2>&1 &
  local xvfb=$!
  trap "kill $xvfb 2>/dev/null || true" EXIT
  for _ in $(seq 100); do [ -e "/tmp/.X11-unix/X$n" ] && break; sleep 0.05; done
  [ -e "/tmp/.X11-unix/X$n" ] || { say "Xvfb did not start on :$n"; exit 1; }
  export DISPLAY=":$n"
  openbox >/dev/null 2>&1 &
  local wm=$!
  trap "kill $wm $xvfb 2>/dev/null || true" EXIT
  say "started Xvfb (pid $xvfb) and openbox (pid $wm) on $DISPLAY"
}

# The Python package (python/, docs/python.md): its abi3 wheel built by maturin (`./x python`:
# release, stripped) and installed with Gymnasium, pytest and Stable-Baselines3 into the torch venv.
PYTHON_PACKAGES=(maturin==1.16.0 gymnasium==1.4.0 pytest==9.2.0 stable-baselines3==2.9.2)
# The example's budget in the tests: 3 of 4 seeds lap the oval by then (the fourth: 24 against
# random actions' 0.6), in about 35 s on one core.
SB3_CHECK_STEPS=6000

setup_python_packages() {
  "$VENV/bin/python" -c 'import maturin, gymnasium, pytest, stable_baselines3' 2>/dev/null && return
  say "installing ${PYTHON_PACKAGES[*]} into $VENV (once; about 10 s)"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check "${PYTHON_PACKAGES[@]}"
}

# "$@": maturin's profile flags (none: the dev profile, whose dependencies the tests built
# already).
build_python() {
  setup_python_packages
  rm -rf target/wheels
  "$VENV/bin/python" -m maturin build "$@" -m python/Cargo.toml \
    -i "$VENV/bin/python" --out target/wheels --auditwheel skip
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps \
    target/wheels/rtrl-*.whl
  say "installed $(basename target/wheels/rtrl-*.whl) into $VENV (its python: $VENV/bin/python)"
}

# The package's tests (python/tests) on its dev-profile wheel, with the rtrl binary of this
# checkout for the sim window (RTRL_BIN where the caller has just built one, as `./x test`'s
# cargo test has), and the Stable-Baselines3 example with a small budget. Nothing may be skipped.
test_python() {
  say "the Python package (pytest python/tests, examples/sb3_sac_oval.py --check)"
  build_python
  if [ -z "${RTRL_BIN:-}" ]; then
    cargo build --bin rtrl
    RTRL_BIN="$PWD/target/debug/rtrl"
  fi
  RTRL_BIN="$RTRL_BIN" RTRL_NO_SKIP=1 "$VENV/bin/python" -m pytest -q python/tests "$@"
  "$VENV/bin/python" examples/sb3_sac_oval.py --steps "$SB3_CHECK_STEPS" --check
}

# The libtorch-free build, what the gaming PC runs: its tree holds no tch, and the tests of what
# the feature changes pass: the policy and remote crates (remote without its trainer), rtrl's
# unit tests and its CLI tests (the commands that learn refuse and say what to use instead), and
# this rtrl driving the sim window with the shipped oval policy. Every other test runs code that
# is the same in both builds, and runs once, in the default build; the Windows program (this
# build for Windows) runs its own tests under Wine. It shares target/ with the default build
# (cargo keeps both feature sets' artifacts apart). "$@": cargo test's arguments.
test_play_build() {
  say "the libtorch-free build (cargo test --no-default-features)"
  if cargo tree -p rtrl --no-default-features -e normal,build --prefix none | grep -qE '^(tch|torch-sys) '; then
    say "the libtorch-free build links tch:"; cargo tree -p rtrl --no-default-features -i tch; exit 1
  fi
  cargo test -p policy -p remote --no-default-features "$@"
  cargo test -p rtrl --no-default-features --bin rtrl --test cli "$@"
  cargo test -p rtrl --no-default-features --test live -- --exact \
    run_watch_opens_a_sim_window_and_the_policy_finishes_a_lap_in_it
}

# The Windows program, rtrl.exe: the libtorch-free build for $WINDOWS_TARGET, in release (what
# ships in the zip is what the Wine tests run, and one build serves both).
build_windows() {
  cargo build --target "$WINDOWS_TARGET" --no-default-features --bin rtrl --release
}

# Wine 8 (Debian 12) keeps its loader outside PATH.
wine_loader() {
  local wine
  for wine in wine64 /usr/lib/wine/wine64 wine; do
    command -v "$wine" && return
  done
  say "Wine not found: install it (apt-get install wine64)"; exit 1
}

# The Windows program under Wine (tests/wine.rs): Wine 8 lacks bcryptprimitives.dll, which
# Rust's standard library imports, so a small one built from tests/wine/bcryptprimitives.c goes
# beside the exe. The Wine prefix lives in target/ and its wineserver is stopped at the end.
test_windows() {
  say "the Windows program under Wine (cargo test --test wine -- --ignored)"
  build_windows
  local dir=target/$WINDOWS_TARGET/release
  x86_64-w64-mingw32-gcc -O2 -shared -o "$dir/bcryptprimitives.dll" \
    tests/wine/bcryptprimitives.c -ladvapi32
  export RTRL_WINE RTRL_WINDOWS_EXE="$PWD/$dir/rtrl.exe"
  RTRL_WINE=$(wine_loader)
  export WINEPREFIX="$PWD/target/wine-prefix" WINEDEBUG=-all
  "$RTRL_WINE" wineboot --init >/dev/null 2>&1
  local status=0
  # The Windows program's own unit tests that need Windows (the console handler that lets go of
  # every key as Windows ends the process), built beside rtrl.exe (release: its dependencies
  # are the exe's) and run under Wine.
  local unit_tests
  unit_tests=$(cargo test --release --target "$WINDOWS_TARGET" --no-default-features --bin rtrl \
    --no-run 2>&1 | grep -o "target/$WINDOWS_TARGET/release/deps/rtrl-[0-9a-f]*\.exe")
  cp "$dir/bcryptprimitives.dll" "$(dirname "$unit_tests")/"
  "$RTRL_WINE" "$unit_tests" stop:: --test-threads 1 || status=$?
  cargo test --test wine "$@" -- --ignored --test-threads 1 || status=$?
  "$(dirname "$(command -v "$RTRL_WINE")")/wineserver" -k 2>/dev/null || true
  return $status
}

# dist/rtrl-windows-x86_64.zip: rtrl.exe (release, stripped), the OpenPlanet plugin folder and
# the Windows quick start. Nothing else is needed on the gaming PC.
dist_windows() {
  build_windows
  local name=rtrl-windows-x86_64 stage=target/dist
  rm -rf "$stage/$name" && mkdir -p "$stage/$name/OpenplanetPlugin/rtrl" dist
  x86_64-w64-mingw32-strip -o "$stage/$name/rtrl.exe" "target/$WINDOWS_TARGET/release/rtrl.exe"
  cp reward/openplanet/info.toml reward/openplanet/main.as "$stage/$name/OpenplanetPlugin/rtrl/"
  cp docs/windows-quickstart.txt "$stage/$name/QUICKSTART.txt"
  cp LICENSE-MIT LICENSE-APACHE "$stage/$name/"
  rm -f "dist/$name.zip"
  (cd "$stage" && python3 -m zipfile -c "$OLDPWD/dist/$name.zip" "$name")
  say "wrote dist/$name.zip ($(du -h "dist/$name.zip" | cut -f1))"
}

case "${1:-help}" in
  setup) setup ;;
  build) setup; cargo build --release --bin rtrl ;;
  build-play) cargo build --release --bin rtrl --no-default-features ;;
  install)
    # The release binary finds libtorch through its rpath, so a copy runs from anywhere.
    setup; cargo build --release --bin rtrl
    dest=${CARGO_HOME:-$HOME/.cargo}/bin
    mkdir -p "$dest" && install -m 755 target/release/rtrl "$dest/rtrl"
    say "installed $dest/rtrl"
    command -v rtrl >/dev/null || say "$dest is not on your PATH: add it (rustup's installer does)" ;;
  tensorboard)
    shift; setup_torch; setup_tensorboard
    exec "$VENV/bin/python" -m tensorboard.main --logdir runs "$@" ;;
  train)
    shift; setup
    cargo build --release --bin rtrl
    target/release/rtrl train "$@" ;;
  test)
    shift; setup; ensure_display
    # Tests run two at a time, one a core. Their networks are small: libtorch's second thread
    # buys nothing (the SAC pendulum test alone: 151 s on two threads, 149 s on one) and two
    # tests with two threads each make libtorch's threads wait on each other.
    export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
    cargo test --workspace "$@"
    # The rtrl that cargo test just built for the CLI and live tests.
    RTRL_BIN="$PWD/target/debug/rtrl" test_python
    test_play_build "$@"
    test_windows ;;
  python) shift; setup; build_python --release --strip ;;
  python-test) shift; setup; ensure_display; test_python "$@" ;;
  test-windows) shift; setup; ensure_display; test_windows "$@" ;;
  build-windows) build_windows ;;
  dist)
    [ "${2:-}" = windows ] || { say "usage: ./x dist windows"; exit 2; }
    dist_windows ;;
  help | -h | --help)
    cat <<HELP
./x setup      install what rtrl needs (apt packages when root, torch venv, cargo config)
./x build      set up, then build target/release/rtrl
./x build-play build target/release/rtrl without libtorch (the play side: no set-up needed)
./x train ...  set up, build, then run \`rtrl train ...\` on the built-in track
./x install    set up, build, then copy target/release/rtrl to ~/.cargo/bin (on rustup's PATH)
./x tensorboard ...  serve TensorBoard on the runs in runs/ (http://localhost:6006)
./x test ...   set up, start Xvfb + openbox when no display is set, run \`cargo test --workspace ...\`,
               then the libtorch-free build's tests (\`--no-default-features\`), then the
               Windows program's under Wine (tests/wine.rs)
./x python     set up, then build the Python package's wheel and install it (with gymnasium)
               into the torch venv: \`import rtrl\` with $VENV/bin/python
./x python-test    set up, then build and test the Python package (pytest, the SB3 example)
./x test-windows   set up, then only the Windows program's tests under Wine
./x build-windows  build target/x86_64-pc-windows-gnu/release/rtrl.exe (no libtorch)
./x dist windows   write dist/rtrl-windows-x86_64.zip: rtrl.exe, the OpenPlanet plugin, a quick start
HELP
    ;;
  *) say "unknown command '$1' (try ./x help)"; exit 2 ;;
esac
