# Writes the `small` preset (seeded, untrained weights) to model/ on the model volume
# when no model is there yet: enough to see the deployment serve end to end before a
# real checkpoint is loaded with deploy/load-model.sh. Not part of
# `kubectl apply -f deploy/k8s/`; run it with `kubectl apply -f deploy/k8s/model/export-job.yaml`.
apiVersion: batch/v1
kind: Job
metadata:
  name: vla-models-export
spec:
  backoffLimit: 2
  ttlSecondsAfterFinished: 600
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vla-models-export
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: export
          image: registry.example.com/robotics/vla-serve:0.1.0
          command:
            - sh
            - -c
            - >-
              if [ -f /models/model/config.json ]; then echo "a model is already at /models/model: left as it is"; exit 0; fi;
              rm -rf /models/model.new &&
              vla-serve export --model small --out /models/model.new &&
              rm -rf /models/model && mv /models/model.new /models/model &&
              echo "wrote the small preset to /models/model"
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
          volumeMounts:
            - name: models
              mountPath: /models
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: vla-models
