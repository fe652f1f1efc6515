# One Canopy server owning one map: a single replica with its own volume. Never scale it
# up: two servers must not share a data directory, and each replica would be a separate
# map. An update replaces the pod (old one stopped first, then the new one started, which
# recovers the map from the volume).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: canopy
  labels:
    app.kubernetes.io/name: canopy
    app.kubernetes.io/component: server
spec:
  serviceName: canopy-headless
  replicas: 1
  podManagementPolicy: OrderedReady
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: canopy
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: canopy
        app.kubernetes.io/component: server
    spec:
      # SIGTERM, then --grace (10 s) for open streams, then the final log sync (wal) or
      # snapshot (snapshot mode), before the kubelet's SIGKILL.
      terminationGracePeriodSeconds: 60
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: canopy-server
          # Built with `docker build -f deploy/Dockerfile -t canopy .` and pushed to a
          # registry the cluster pulls from; pin a tag (not latest) so rollbacks are exact.
          image: canopy:latest
          imagePullPolicy: IfNotPresent
          # Appended to the entrypoint:
          # canopy-server serve --listen 0.0.0.0:50051 --data-dir /var/lib/canopy
          args:
            - --durability
            - wal
            - --snapshot-every-frames
            - "1000"
            - --snapshot-every-s
            - "300"
            # With the token / TLS secrets below (flags being added):
            # - --auth-token-file
            # - /etc/canopy/auth/token
            # - --tls-cert
            # - /etc/canopy/tls/tls.crt
            # - --tls-key
            # - /etc/canopy/tls/tls.key
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # Kubernetes' gRPC probes (GA in 1.27) call grpc.health.v1.Health/Check, which the
          # server answers without a token. They speak plaintext only: with --tls-cert,
          # replace each `grpc:` by `tcpSocket: {port: grpc}`.
          #
          # While the map is recovered (newest snapshot plus the log after it) health says
          # NOT_SERVING, overall too: the startup probe allows 10 minutes; raise
          # failureThreshold for large maps or long logs, or the liveness probe would
          # restart it mid-recovery.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 120
          # canopy.v1.MapService turns NOT_SERVING as soon as shutdown starts.
          readinessProbe:
            grpc:
              port: 50051
              service: canopy.v1.MapService
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            # Map memory grows with what is known (the Ouster recording's 12.7 M-node map is
            # ~100 MB; a snapshot clones the map); size the limit to the area mapped.
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/canopy
            # - name: auth
            #   mountPath: /etc/canopy/auth
            #   readOnly: true
            # - name: tls
            #   mountPath: /etc/canopy/tls
            #   readOnly: true
      # Optional secrets, e.g.
      #   kubectl create secret generic canopy-auth --from-file=token=./token
      #   kubectl create secret tls canopy-tls --cert=server.crt --key=server.key
      # volumes:
      #   - name: auth
      #     secret:
      #       secretName: canopy-auth
      #       defaultMode: 0440
      #   - name: tls
      #     secret:
      #       secretName: canopy-tls
      #       defaultMode: 0440
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: canopy
      spec:
        accessModes: ["ReadWriteOnce"]
        # storageClassName: fast-ssd   # the log is fsync'ed per frame batch: prefer SSDs
        resources:
          requests:
            storage: 10Gi
