# The model volume: the model directory (config.json, model.safetensors [, tokenizer.json,
# adaptor.safetensors], or a LeRobot policy directory) at model/ on it, mounted read-only
# at /models by every replica. An empty volume leaves the replicas waiting in their
# `wait-for-model` init container; deploy/load-model.sh copies a model onto it (through
# model/loader.yaml), or model/export-job.yaml writes a seeded preset to try the setup.
# ReadWriteMany: the loader writes while the replicas, on any node, read; it needs a
# storage class of a shared file system (NFS, CephFS, EFS, Filestore, Azure Files). On
# block storage (ReadWriteOnce only), give each replica its own copy instead: a
# volumeClaimTemplate of a StatefulSet, or an emptyDir filled by an init container.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: vla-models
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
