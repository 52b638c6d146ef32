#!/bin/sh
# deploy/collect.sh BINARY OUT: what the image's last stage copies: OUT/bin/hexgait (the binary,
# debug info stripped), OUT/bin/hexgait-full (the one beside it that links libtorch, to which
# hexgait hands the commands that need it) and OUT/lib/ (the libraries they link that a Debian
# base lacks: libtorch's own, found through hexgait-full's RUNPATH). The Dockerfile's build stage runs it; deploy/smoke.sh
# runs it on a binary built here (target/image/).
set -eu
bin=$1
out=$2
full=$(dirname "$bin")/hexgait-full
for b in "$bin" "$full"; do
  if [ ! -x "$b" ]; then
    echo "collect.sh: $b is not an executable; build both first (cargo build --release --bin hexgait --bin hexgait-full)" >&2
    exit 1
  fi
done
rm -rf "$out"
mkdir -p "$out/bin" "$out/lib"
for pair in "$bin:hexgait" "$full:hexgait-full"; do
  from=${pair%:*}
  to=$out/bin/${pair##*:}
  if command -v objcopy >/dev/null 2>&1; then
    objcopy --strip-debug "$from" "$to"
  else
    cp "$from" "$to"
  fi
done
bin=$full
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
