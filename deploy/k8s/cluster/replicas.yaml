# Three Canopy replicas of one map, fed by its JetStream log on the NATS cluster
# (nats.yaml). Each replica consumes the stream in order, so replicas at the same version
# hold the same map; any of them takes frames and queries. They keep nothing on disk: a new
# or restarted pod loads the newest snapshot from the JetStream object store and catches up
# from the stream, so a Deployment (no volumes, no stable names) is enough.
#
# The single-server files one folder up (../statefulset.yaml, ../service.yaml) are a
# separate setup with its own map; the labels here (component: replica) keep the two apart.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: canopy-replica
  labels:
    app.kubernetes.io/name: canopy
    app.kubernetes.io/component: replica
spec:
  replicas: 3
  # One new pod before an old one goes: two replicas keep serving during an update.
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: canopy
      app.kubernetes.io/component: replica
  template:
    metadata:
      labels:
        app.kubernetes.io/name: canopy
        app.kubernetes.io/component: replica
    spec:
      # SIGTERM, then --grace (10 s) for open streams; nothing to sync (the log is in
      # JetStream).
      terminationGracePeriodSeconds: 30
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: canopy
                    app.kubernetes.io/component: replica
      containers:
        - name: canopy-server
          # Built with `docker build -f deploy/Dockerfile -t canopy .` and pushed to a
          # registry the cluster pulls from; pin a tag (not latest) so rollbacks are exact.
          image: canopy:latest
          imagePullPolicy: IfNotPresent
          # Replaces the image's entrypoint, which serves a --data-dir.
          command:
            - canopy-server
            - serve
            - --listen
            - 0.0.0.0:50051
            - --nats
            - nats://nats-0.nats-headless:4222,nats://nats-1.nats-headless:4222,nats://nats-2.nats-headless:4222
            - --map
            - default
            # The map's stream and snapshot bucket on all three NATS nodes.
            - --nats-replicas
            - "3"
          # The same sensor-model flags on every replica, e.g.
          # args: ["--resolution", "0.1"]
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # Kubernetes' gRPC probes call grpc.health.v1.Health/Check (no token needed;
          # plaintext only: with --tls-cert, replace each `grpc:` by
          # `tcpSocket: {port: grpc}`). A replica says NOT_SERVING while it loads the newest
          # snapshot and catches up from far behind: the startup probe allows 10 minutes;
          # raise failureThreshold for large maps. Readiness takes a replica that falls far
          # behind out of the Service until it has caught up.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 120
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
            # Each replica holds the whole map in memory (the Ouster recording's 12.7 M-node
            # map is ~100 MB; the snapshot writer clones it).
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
            # Scratch space only; the image's /var/lib/canopy is not used.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
---
# Clients connect to canopy-replica:50051. gRPC keeps one long-lived connection per URL,
# which kube-proxy puts on one ready replica; a client fails over only between the URLs it
# was given, so give the Service's URL once per replica:
#   S=http://canopy-replica:50051; canopy --server $S,$S,$S info
# Each entry is its own connection; when a replica goes, the calls on its connections go to
# the next entry, and the entry reconnects to a replica that is still ready.
apiVersion: v1
kind: Service
metadata:
  name: canopy-replica
  labels:
    app.kubernetes.io/name: canopy
    app.kubernetes.io/component: replica
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: canopy
    app.kubernetes.io/component: replica
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
---
# At most one replica down at a time for drains and upgrades.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: canopy-replica
  labels:
    app.kubernetes.io/name: canopy
    app.kubernetes.io/component: replica
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: canopy
      app.kubernetes.io/component: replica
