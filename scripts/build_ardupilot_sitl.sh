#!/usr/bin/env bash
# Build ArduCopter's SITL (with its ship simulation) from local git mirrors,
# as ../shared/ARDUPILOT_SITL.md describes. Not part of the README's two
# commands or CI: a fresh machine has no mirrors.
#
#   scripts/build_ardupilot_sitl.sh MIRRORS [PREFIX]
#
# MIRRORS holds bare-ish git directories named OWNER+NAME/repo (what the
# `fetch` tool brings: blitzy-public-samples/ardupilot-blitzy, ArduPilot/waf,
# ArduPilot/mavlink, ArduPilot/pymavlink, ArduPilot/littlefs, dronecan/DSDL,
# dronecan/dronecan_dsdlc, dronecan/libcanard, dronecan/pydronecan).
# PREFIX (default ~/.cache/ardupilot) gets src/ and bin/arducopter plus the
# parameter files the SITL tests and `sitl-mock demo --ardupilot` expect.
set -euo pipefail

mirrors=${1:?usage: $0 MIRRORS [PREFIX]}
prefix=${2:-$HOME/.cache/ardupilot}
src=$prefix/src

# Extract the tree at COMMIT of a mirror into a folder, leaving out blobs the
# snapshot lacks (git archive aborts on them otherwise).
extract() {
    local repo=$1 commit=$2 dest=$3
    local -a excludes=()
    while IFS= read -r path; do
        excludes+=(":(exclude)$path")
    done < <(git -C "$repo" ls-tree -r -l "$commit" \
        | awk -F'\t' '{split($1, a, " "); if (a[1] != "160000" && a[4] == "BAD") print $2}')
    mkdir -p "$dest"
    git -C "$repo" archive "$commit" -- . "${excludes[@]}" 2>/dev/null | tar -x -C "$dest"
}

top=$mirrors/blitzy-public-samples+ardupilot-blitzy/repo
[ -d "$top" ] || { echo "no ArduPilot mirror at $top" >&2; exit 2; }
rm -rf "$src"
echo "extracting ArduPilot into $src"
extract "$top" HEAD "$src"

# Each submodule at the commit the tree pins.
declare -A origin=(
    [modules/waf]=ArduPilot+waf
    [modules/mavlink]=ArduPilot+mavlink
    [modules/littlefs]=ArduPilot+littlefs
    [modules/DroneCAN/DSDL]=dronecan+DSDL
    [modules/DroneCAN/dronecan_dsdlc]=dronecan+dronecan_dsdlc
    [modules/DroneCAN/libcanard]=dronecan+libcanard
    [modules/DroneCAN/pydronecan]=dronecan+pydronecan
)
pinned() { git -C "$1" ls-tree HEAD "$2" | awk '{print $3}'; }
for path in "${!origin[@]}"; do
    commit=$(pinned "$top" "$path")
    echo "  $path at ${commit:0:8}"
    extract "$mirrors/${origin[$path]}/repo" "$commit" "$src/$path"
done
commit=$(git -C "$mirrors/ArduPilot+mavlink/repo" ls-tree "$(pinned "$top" modules/mavlink)" pymavlink | awk '{print $3}')
echo "  modules/mavlink/pymavlink at ${commit:0:8}"
extract "$mirrors/ArduPilot+pymavlink/repo" "$commit" "$src/modules/mavlink/pymavlink"

# gcc 12 stops on an unused variable in littlefs.
sed -i "s/'-Wno-format',/'-Wno-format', '-Wno-unused-variable',/" "$src/Tools/ardupilotwaf/littlefs.py"
grep -q "Wno-unused-variable" "$src/Tools/ardupilotwaf/littlefs.py" \
    || echo "warning: littlefs.py not patched (its cflags changed?)" >&2

cd "$src"
git init -q && git add -A && git -c user.name=build -c user.email=build@localhost commit -qm snapshot
python3 -m venv "$prefix/apvenv"
"$prefix/apvenv/bin/pip" install -q empy==3.3.4 pexpect future lxml pymavlink setuptools
# shellcheck disable=SC1091
. "$prefix/apvenv/bin/activate"
./waf configure --board sitl --disable-networking --no-submodule-update
./waf copter -j"$(nproc)"

mkdir -p "$prefix/bin"
cp build/sitl/bin/arducopter "$prefix/bin/"
cp Tools/autotest/default_params/copter.parm "$prefix/bin/"
echo "built $prefix/bin/arducopter"
