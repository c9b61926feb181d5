# vla-serve replicas on NVIDIA GPUs, one GPU each: the same Deployment as
# ../deployment.yaml (name, labels, ports, probes, drain, model volume), so the Services,
# Envoy, the PodMonitor and the HPA serve it unchanged; only the image (built with
# `--features cuda`, deploy/Dockerfile.cuda), `--device cuda` and the resources differ.
# Apply it after the rest, in place of the CPU one:
#   kubectl apply -f deploy/k8s/ && kubectl apply -f deploy/k8s/gpu/
# The cluster needs the NVIDIA device plugin (or the GPU Operator), which offers
# `nvidia.com/gpu` on GPU nodes.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-serve
  labels:
    app.kubernetes.io/name: vla-serve
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: vla-serve
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vla-serve
    spec:
      # Longer than the preStop pause plus the drain deadline (VLA_DRAIN_SECS).
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        # The model volume's files are readable by the image's user.
        fsGroup: 10001
      initContainers:
        # Until a model is on the volume (deploy/load-model.sh puts one there), the pod
        # waits here, saying why in `kubectl logs POD -c wait-for-model`, instead of
        # crash-looping on a server that cannot load it.
        - name: wait-for-model
          image: registry.example.com/robotics/vla-serve:0.1.0-cuda
          command:
            - sh
            - -c
            - >-
              until [ -f /models/model/config.json ]; do
              echo "no model at /models/model (no config.json on the vla-models volume):
              load one with deploy/load-model.sh MODEL_DIR, see deploy/README.md";
              sleep 10; done
          env:
            # The CUDA image exposes every GPU by default; this container needs none.
            - name: NVIDIA_VISIBLE_DEVICES
              value: void
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      containers:
        - name: vla-serve
          # Built and pushed by deploy/build-image.sh --cuda --push: replace the
          # placeholder registry `registry.example.com/robotics` with yours.
          image: registry.example.com/robotics/vla-serve:0.1.0-cuda
          # On CUDA device 0, the pod's one GPU; without it the server fails to start
          # rather than serving on the CPU (`--device auto` would).
          args: ["serve", "--device", "cuda"]
          env:
            - name: VLA_MODEL
              value: /models/model
            - name: VLA_DRAIN_SECS
              value: "30"
            - name: VLA_MAX_CACHE_BYTES
              value: "2147483648"
          ports:
            - name: http
              containerPort: 8000
            - name: grpc
              containerPort: 50051
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            failureThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 30
            periodSeconds: 10
          lifecycle:
            preStop:
              # Let Envoy and the Service see the pod leave before SIGTERM starts the drain.
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      # GPU nodes are commonly tainted so that only pods asking for a GPU land there.
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: vla-models
