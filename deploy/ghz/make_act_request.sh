#!/usr/bin/env bash
# Builds one diffclone.v1.ActRequest for ghz from an image (or a zero embedding), with protoc
# from Debian's protobuf-compiler: no C++ or Python needed.
#
#   deploy/ghz/make_act_request.sh --image photo.jpg -o act.bin          # for ghz -B act.bin
#   deploy/ghz/make_act_request.sh --image photo.jpg --json -o act.json  # for ghz -D act.json
#   deploy/ghz/make_act_request.sh --embedding-dim 2048 -o act.bin       # models without encoder
#
# The binary is count-delimited (the message prefixed by its length as a varint): ghz reads -b
# / -B data as count-delimited messages first and falls back to a single bare message, and a
# bare ActRequest can happen to parse as count-delimited garbage; a prefixed one cannot.
# --bare writes the message alone (what `protoc --decode` reads back).
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
proto_dir="$repo/proto"

image=""
embedding_dim=""
joints="0,0,0,0,0,0,0"
samples=1
steps=0
scheduler=""
model=""
seed=""
out=""
format="binary"

usage() {
  cat <<'EOF'
usage: make_act_request.sh (--image FILE | --embedding-dim N) [-o OUT] [options]
  --image FILE         JPEG or PNG sent as observation.image (the server decodes it)
  --embedding-dim N    send N zeros as observation.embedding instead of an image
  --joints a,b,...     joint positions in radians (default: 7 zeros)
  --samples N          num_samples (default 1)
  --steps N            num_inference_steps (default 0: the model's)
  --scheduler S        ddpm or ddim (default: the model's)
  --model NAME         model (default: the server's default)
  --seed S             noise seed (default: unset, the server draws one)
  --json               write JSON for ghz -d / -D (bytes as base64) instead of binary
  --bare               binary without the length prefix
  -o OUT               output file (default: stdout)
EOF
  exit 2
}

while [[ $# -gt 0 ]]; do
  case "$1" in
    --image) image="$2"; shift 2 ;;
    --embedding-dim) embedding_dim="$2"; shift 2 ;;
    --joints) joints="$2"; shift 2 ;;
    --samples) samples="$2"; shift 2 ;;
    --steps) steps="$2"; shift 2 ;;
    --scheduler) scheduler="$2"; shift 2 ;;
    --model) model="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;
    --json) format="json"; shift ;;
    --bare) format="bare"; shift ;;
    -o) out="$2"; shift 2 ;;
    -h|--help) usage ;;
    *) echo "make_act_request.sh: unknown argument $1" >&2; usage ;;
  esac
done

die() { echo "make_act_request.sh: $*" >&2; exit 2; }

if [[ -n "$image" && -n "$embedding_dim" ]]; then die "--image and --embedding-dim exclude each other"; fi
if [[ -z "$image" && -z "$embedding_dim" ]]; then die "give --image FILE or --embedding-dim N"; fi
[[ "$samples" =~ ^[0-9]+$ ]] || die "--samples must be a whole number"
[[ "$steps" =~ ^[0-9]+$ ]] || die "--steps must be a whole number"
[[ -z "$seed" || "$seed" =~ ^[0-9]+$ ]] || die "--seed must be a whole number"
[[ "$joints" =~ ^[-+0-9.eE,\ ]+$ ]] || die "--joints must be comma-separated numbers"
case "$scheduler" in
  "") scheduler_enum="" ;;
  ddpm) scheduler_enum="SCHEDULER_DDPM" ;;
  ddim) scheduler_enum="SCHEDULER_DDIM" ;;
  *) die "--scheduler must be ddpm or ddim" ;;
esac
if [[ -n "$image" ]]; then
  [[ -r "$image" ]] || die "cannot read $image"
  magic="$(head -c 8 "$image" | od -An -tx1 | tr -d ' \n')"
  [[ "$magic" == ffd8ff* || "$magic" == 89504e470d0a1a0a ]] || die "$image is not a JPEG or PNG"
fi
if [[ -n "$embedding_dim" ]]; then
  [[ "$embedding_dim" =~ ^[1-9][0-9]*$ ]] || die "--embedding-dim must be a positive number"
fi
zeros() { local n="$1" sep="$2"; local s="0"; for ((i = 1; i < n; i++)); do s+="${sep}0"; done; echo "$s"; }

emit() { if [[ -n "$out" ]]; then cat > "$out"; else cat; fi; }

if [[ "$format" == "json" ]]; then
  {
    printf '{\n  "observation": {\n    "jointPositions": [%s],\n' "${joints// /}"
    if [[ -n "$image" ]]; then
      printf '    "image": "%s"\n' "$(base64 -w0 "$image")"
    else
      printf '    "embedding": [%s]\n' "$(zeros "$embedding_dim" ,)"
    fi
    printf '  },\n  "numSamples": %s' "$samples"
    [[ "$steps" != 0 ]] && printf ',\n  "numInferenceSteps": %s' "$steps"
    [[ -n "$scheduler_enum" ]] && printf ',\n  "scheduler": "%s"' "$scheduler_enum"
    [[ -n "$model" ]] && printf ',\n  "model": "%s"' "$model"
    # proto3 JSON writes 64-bit integers as strings.
    [[ -n "$seed" ]] && printf ',\n  "seed": "%s"' "$seed"
    printf '\n}\n'
  } | emit
  exit 0
fi

command -v protoc > /dev/null || die "protoc not found (apt-get install protobuf-compiler)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# Text format; the image goes in as octal escapes, which text format reads for any byte.
{
  [[ -n "$model" ]] && printf 'model: "%s"\n' "$model"
  printf 'observation {\n  joint_positions: [%s]\n' "$joints"
  if [[ -n "$image" ]]; then
    printf '  image: "'
    od -An -v -to1 "$image" | tr -s ' \n' ' ' | sed -e 's/^ //' -e 's/ $//' -e 's/ /\\/g' -e 's/^/\\/'
    printf '"\n'
  else
    printf '  embedding: [%s]\n' "$(zeros "$embedding_dim" ,)"
  fi
  printf '}\nnum_samples: %s\nnum_inference_steps: %s\n' "$samples" "$steps"
  [[ -n "$scheduler_enum" ]] && printf 'scheduler: %s\n' "$scheduler_enum"
  [[ -n "$seed" ]] && printf 'seed: %s\n' "$seed"
  true
} > "$tmp/request.txt"

protoc --proto_path="$proto_dir" --encode=diffclone.v1.ActRequest diffclone/v1/policy.proto \
  < "$tmp/request.txt" > "$tmp/request.bin"

if [[ "$format" == "bare" ]]; then
  emit < "$tmp/request.bin"
  exit 0
fi

# The varint length prefix, 7 bits a byte, low bits first.
n="$(stat -c %s "$tmp/request.bin")"
prefix=""
while ((n >= 128)); do
  prefix+="$(printf '\\x%02x' $(((n & 127) | 128)))"
  n=$((n >> 7))
done
prefix+="$(printf '\\x%02x' "$n")"
{ printf '%b' "$prefix"; cat "$tmp/request.bin"; } | emit
