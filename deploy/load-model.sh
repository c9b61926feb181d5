#!/usr/bin/env bash
# Copies a model directory onto the model volume (the `vla-models` claim, k8s/pvc.yaml)
# as model/, where the replicas read it (VLA_MODEL=/models/model):
#
#   deploy/load-model.sh /path/to/model            # kubectl's current namespace
#   deploy/load-model.sh /path/to/model -n robots  # any kubectl options after the path
#
# The directory is vla-serve's (config.json, model.safetensors [, tokenizer.json,
# adaptor.safetensors]) or a LeRobot pi0 / pi0.5 policy directory as `save_pretrained`
# writes it (its config.json and model.safetensors, with PaliGemma's tokenizer.json put
# beside them). It goes through a short-lived pod that mounts the volume writable
# (k8s/model/loader.yaml): copied to model.new, then renamed over model/, so a replica
# starting meanwhile never reads half a model. Replicas waiting for a model start on
# their own; running ones keep the model they loaded until
# `kubectl rollout restart deployment/vla-serve`.
set -euo pipefail
deploy="$(cd "$(dirname "$0")" && pwd)"

[ $# -ge 1 ] || { sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
dir="$1"
shift
kubectl=(kubectl "$@")
pod=vla-models-loader

[ -d "$dir" ] || { echo "no directory $dir" >&2; exit 1; }
for f in config.json model.safetensors; do
    [ -f "$dir/$f" ] || { echo "$dir has no $f: not a model directory (see deploy/README.md)" >&2; exit 1; }
done

"${kubectl[@]}" apply -f "$deploy/k8s/model/loader.yaml"
trap '"${kubectl[@]}" delete pod "$pod" --ignore-not-found --wait=false >/dev/null' EXIT
"${kubectl[@]}" wait --for=condition=Ready "pod/$pod" --timeout=300s
"${kubectl[@]}" exec "$pod" -- rm -rf /models/model.new
echo "copying $dir ($(du -sh "$dir" | cut -f1)) to the volume"
"${kubectl[@]}" cp "$dir" "$pod:/models/model.new"
swap='test -f /models/model.new/config.json && rm -rf /models/model.old'
swap+=' && { [ ! -e /models/model ] || mv /models/model /models/model.old; }'
swap+=' && mv /models/model.new /models/model && rm -rf /models/model.old && ls -l /models/model'
"${kubectl[@]}" exec "$pod" -- sh -c "$swap"
echo "model loaded; running replicas keep theirs until: kubectl rollout restart deployment/vla-serve"
