# A pod that holds the model volume writable, for deploy/load-model.sh to copy a model
# directory onto it with `kubectl cp`; the script deletes it afterwards. Not part of
# `kubectl apply -f deploy/k8s/` (that is not recursive).
apiVersion: v1
kind: Pod
metadata:
  name: vla-models-loader
  labels:
    app.kubernetes.io/name: vla-models-loader
spec:
  restartPolicy: Never
  securityContext:
    runAsNonRoot: true
    runAsUser: 10001
    fsGroup: 10001
  containers:
    - name: loader
      # The server's image: it has the `tar` that `kubectl cp` runs.
      image: registry.example.com/robotics/vla-serve:0.1.0
      command: ["sleep", "3600"]
      resources:
        requests:
          cpu: 100m
          memory: 128Mi
      volumeMounts:
        - name: models
          mountPath: /models
  volumes:
    - name: models
      persistentVolumeClaim:
        claimName: vla-models
