#!/bin/sh
# deploy/collect.sh BINARY OUT: what the image's last stage copies: OUT/bin/hexgait (the binary,
# debug info stripped) and OUT/lib/ (the libraries it links that a Debian base lacks: libtorch's
# own, found through the binary's RUNPATH). The Dockerfile's build stage runs it; deploy/smoke.sh
# runs it on a binary built here (target/image/).
set -eu
bin=$1
out=$2
if [ ! -x "$bin" ]; then
  echo "collect.sh: $bin is not an executable; build it first (cargo build --release --bin hexgait)" >&2
  exit 1
fi
rm -rf "$out"
mkdir -p "$out/bin" "$out/lib"
if command -v objcopy >/dev/null 2>&1; then
  objcopy --strip-debug "$bin" "$out/bin/hexgait"
else
  cp "$bin" "$out/bin/hexgait"
fi
ldd "$bin" | awk '$2 == "=>" && $3 ~ /^\// { print $3 }' | while read -r lib; do
  case "$lib" in
    # The base image's own (glibc, libstdc++, libgcc_s): Debian bookworm, like the build.
    /lib/* | /lib64/* | /usr/lib/*) ;;
    *) cp -L "$lib" "$out/lib/" ;;
  esac
done
if ldd "$bin" | grep -q "not found"; then
  echo "collect.sh: $bin links libraries that were not found:" >&2
  ldd "$bin" | grep "not found" >&2
  exit 1
fi
echo "collect.sh: $(du -sh "$out" | cut -f1) in $out ($(ls "$out/lib" | wc -l) libraries)"
