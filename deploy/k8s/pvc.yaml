# The model directory (config.json, model.safetensors [, tokenizer.json,
# adapter.safetensors]) under model/ on this volume, mounted read-only at /models.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: vla-models
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 20Gi
