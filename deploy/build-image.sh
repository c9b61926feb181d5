#!/usr/bin/env bash
# Builds the vla-serve image, tags it for a registry and (with --push) pushes it, so the
# Kubernetes manifests can pull it. Run from anywhere; it builds the repository it is in.
#
#   REGISTRY=registry.example.com/robotics deploy/build-image.sh            # CPU image
#   REGISTRY=registry.example.com/robotics deploy/build-image.sh --cuda     # GPU image
#   REGISTRY=... deploy/build-image.sh --cuda --push                        # and push it
#   deploy/build-image.sh --dry-run                                         # print only
#
# The tag is the crate's version (Cargo.toml), with `-cuda` for the GPU image:
# $REGISTRY/vla-serve:0.1.0 and $REGISTRY/vla-serve:0.1.0-cuda. The manifests in k8s/
# name exactly these under the placeholder registry `registry.example.com/robotics`;
# replace it there with yours (deploy/README.md shows a one-line sed). Log in first
# (`docker login $REGISTRY`) for --push.
#
# Extra `docker build` arguments go after `--`, e.g. for the GPU image
#   deploy/build-image.sh --cuda -- --build-arg CUDA_COMPUTE_CAP=90
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"

registry="${REGISTRY:-registry.example.com/robotics}"
flavour=cpu push=false run=
while [ $# -gt 0 ]; do
    case "$1" in
        --cuda) flavour=cuda ;;
        --push) push=true ;;
        --dry-run) run=echo ;;
        --) shift; break ;;
        -h | --help) sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

version=$(sed -n 's/^version = "\(.*\)"$/\1/p' "$repo/Cargo.toml" | head -1)
[ -n "$version" ] || { echo "no version in $repo/Cargo.toml" >&2; exit 1; }
case "$flavour" in
    cpu) dockerfile=deploy/Dockerfile tag="$version" ;;
    cuda) dockerfile=deploy/Dockerfile.cuda tag="$version-cuda" ;;
esac
image="${registry%/}/vla-serve:$tag"

$run docker build -f "$repo/$dockerfile" -t "$image" "$@" "$repo"
if $push; then
    $run docker push "$image"
fi
echo "image: $image"
