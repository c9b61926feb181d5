# vla-serve replicas. Each keeps its sessions' reuse caches in memory, so requests of a
# session must keep reaching the same pod: clients reach the pods through Envoy
# (envoy.yaml), which hashes `x-session-id` onto the ring of pods.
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
      containers:
        - name: vla-serve
          image: vla-serve:latest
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
