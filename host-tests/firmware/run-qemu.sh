#!/usr/bin/env bash
# Builds the Rust firmware (rust/) and the C firmware (c/, through speal.h and the thumbv7em
# libspeal.a) for two emulated boards, runs each under qemu-system-arm and checks that it
# registers the pair bit for bit as the host's no_std build does (data/expected.bin):
#
#   MPS2 AN386 (Cortex-M4F): arena in the PSRAM at 0x21000000
#   MPS2 AN500 (Cortex-M7):  arena in the PSRAM at 0x60000000
#
# `-icount shift=0` gives every guest instruction 1 ns of virtual time, so the SysTick counts
# are deterministic; each firmware converts them to instructions with a calibration loop.
# Prints one line per (language, board): guest instructions per stage and in total, the
# stack used, and the verdict (and, on AN386, the instructions per call and the error of the
# transcendental functions on the engine's hot paths, libm against micromath); exits non-zero on any build failure, heap symbol in a linker
# map, mismatch or timeout. Needs qemu-system-arm, gcc-arm-none-eabi and the Rust target
# thumbv7em-none-eabihf (Debian: apt-get install qemu-system-arm gcc-arm-none-eabi
# libnewlib-arm-none-eabi; rustup target add thumbv7em-none-eabihf).
#
#   host-tests/firmware/run-qemu.sh [--summary FILE]   (FILE: the lines printed, for benches)
set -euo pipefail
FW=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$FW/../.." && pwd)
OUT=${SPEAL_FIRMWARE_OUT:-$ROOT/target/firmware}
TIMEOUT=${SPEAL_QEMU_TIMEOUT:-600}
SUMMARY=
if [ "${1:-}" = --summary ]; then SUMMARY=$2; fi
TARGET=thumbv7em-none-eabihf
# The firmwares are bare-metal builds: no host flags.
unset RUSTFLAGS CARGO_BUILD_RUSTFLAGS CARGO_ENCODED_RUSTFLAGS

fail() { echo "run-qemu: $*" >&2; exit 1; }
for tool in qemu-system-arm arm-none-eabi-gcc arm-none-eabi-nm cargo; do
    command -v $tool >/dev/null || fail "$tool is not installed (see the header of $0)"
done
mkdir -p "$OUT"

echo "building libspeal.a for $TARGET" >&2
(cd "$ROOT" && cargo build --quiet -p speal-ffi --target $TARGET --release)
LIB=$ROOT/target/$TARGET/release/libspeal.a

# A heap would show up as an allocator or sbrk symbol in the map.
no_heap() {
    if grep -Eq '\b(malloc|calloc|realloc|_sbrk|__rust_alloc|__rdl_alloc|__rg_alloc|__rust_no_alloc_shim_is_unstable)\b' "$1"; then
        fail "$1: the image links a heap allocator"
    fi
}

# The arena symbol must lie in the board's PSRAM.
arena_in() {
    local elf=$1 symbol=$2 base=$3 addr
    addr=$(arm-none-eabi-nm "$elf" | awk -v s="$symbol" '$3 ~ s && !n++ {print $1}')
    [ -n "$addr" ] || fail "$elf: no arena symbol $symbol"
    (( 16#$addr >= base && 16#$addr < base + (16 << 20) )) \
        || fail "$elf: arena at 0x$addr, outside the PSRAM at $(printf '%#x' "$base")"
}

build_rust() {
    # One target folder for both boards: only the firmware crate is rebuilt for the other.
    local board=$1 dir=$OUT/rust
    (cd "$FW/rust" && CARGO_TARGET_DIR=$dir cargo build --quiet --locked --release \
        --target $TARGET --features "$board")
    ELF=$dir/$TARGET/release/speal-firmware
    MAP=$dir/$TARGET/release/speal-firmware.map
    ARENA_SYMBOL=ARENA
}

build_c() {
    local board=$1 cpu=$2 dir=$OUT/c-$1 fpu
    mkdir -p "$dir"
    case $cpu in cortex-m4) fpu=fpv4-sp-d16 ;; *) fpu=fpv5-d16 ;; esac
    arm-none-eabi-gcc -mcpu="$cpu" -mthumb -mfloat-abi=hard -mfpu=$fpu -O2 -g -std=c11 \
        -Wall -Wextra -Werror -ffreestanding -ffunction-sections -fdata-sections -nostdlib \
        -I "$ROOT/core/include" -I "$FW/data" -Wa,-I,"$FW/data" \
        "$FW/c/startup.c" "$FW/c/main.c" "$FW/c/data.S" "$LIB" -lgcc \
        -L "$FW/c/boards/$board" -T "$FW/c/firmware.ld" -Wl,--gc-sections -Wl,-z,noexecstack \
        -Wl,-Map="$dir/firmware.map" -o "$dir/firmware.elf"
    ELF=$dir/firmware.elf
    MAP=$dir/firmware.map
    ARENA_SYMBOL='^arena$'
}

status=0
lines=()
for entry in an386:cortex-m4:0x21000000 an500:cortex-m7:0x60000000; do
    IFS=: read -r board cpu psram <<<"$entry"
    for lang in rust c; do
        echo "building the $lang firmware for $board" >&2
        "build_$lang" "$board" "$cpu"
        no_heap "$MAP"
        arena_in "$ELF" "$ARENA_SYMBOL" $((psram))
        log=$OUT/$lang-$board.log
        set +e
        timeout "$TIMEOUT" qemu-system-arm -M "mps2-$board" -cpu "$cpu" -nographic \
            -monitor none -serial none -semihosting-config enable=on,target=native \
            -icount shift=0 -kernel "$ELF" >"$log" 2>&1
        rc=$?
        set -e
        stages=$(awk '$1 == "stage" {printf "%s %s  ", $2, $6}' "$log")
        total=$(awk '$1 == "total" {print $5}' "$log")
        stack=$(awk '$1 == "stack" {print $2}' "$log")
        if [ $rc -eq 0 ] && grep -q '^bit-identical to the host golden: yes' "$log"; then
            verdict=bit-identical
        else
            verdict="FAILED (exit $rc; $log)"
            status=1
        fi
        line=$(printf '%-4s %-5s %s total %s  stack %s  %s' "$lang" "$board" "$stages" \
            "${total:-?}" "${stack:-?}" "$verdict")
        echo "$line"
        lines+=("$line")
        [ $rc -eq 0 ] || sed 's/^/    /' "$log" >&2
        if [ $lang = rust ] && [ $board = an386 ]; then
            # The transcendental functions of the hot paths: libm against micromath.
            tlog=$OUT/transcendentals-$board.log
            if timeout "$TIMEOUT" qemu-system-arm -M "mps2-$board" -cpu "$cpu" -nographic \
                -monitor none -serial none -semihosting-config enable=on,target=native \
                -icount shift=0 -kernel "$(dirname "$ELF")/transcendentals" >"$tlog" 2>&1; then
                sed -n 's/^fn /    /p' "$tlog"
            else
                echo "transcendentals: FAILED ($tlog)"
                status=1
            fi
        fi
    done
done
if [ -n "$SUMMARY" ]; then printf '%s\n' "${lines[@]}" >"$SUMMARY"; fi
exit $status
