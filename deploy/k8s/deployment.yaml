# vla-serve replicas. Each keeps its sessions' reuse caches in memory, so requests of a
# session must keep reaching the same pod: clients reach the pods through Envoy
# (envoy.yaml), which hashes `x-session-id` onto the ring of pods. This is the CPU image;
# gpu/deployment.yaml is the same Deployment on NVIDIA GPUs.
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
          image: registry.example.com/robotics/vla-serve:0.1.0
          command:
            - sh
            - -c
            - >-
              until [ -f /models/model/config.json ]; do
              echo "no model at /models/model (no config.json on the vla-models volume):
              load one with deploy/load-model.sh MODEL_DIR, see deploy/README.md";
              sleep 10; done
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      containers:
        - name: vla-serve
          # Built and pushed by deploy/build-image.sh --push: replace the placeholder
          # registry `registry.example.com/robotics` with yours.
          image: registry.example.com/robotics/vla-serve:0.1.0
          args: ["serve"]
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
              memory: 8Gi
            limits:
              memory: 16Gi
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: vla-models
