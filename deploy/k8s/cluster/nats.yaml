# A 3-node NATS JetStream cluster holding the map's log and snapshots for the Canopy
# replicas (replicas.yaml). Each node keeps its JetStream store on its own volume; the
# stream and the snapshot bucket are replicated on all three (canopy-server
# --nats-replicas 3), so the cluster goes on with one node down and refuses writes (keeps
# serving what it has) with two down.
#
# The nodes find each other through the headless service: nats-N.nats-headless.
apiVersion: v1
kind: Service
metadata:
  name: nats-headless
  labels:
    app.kubernetes.io/name: nats
spec:
  clusterIP: None
  # Routes must resolve before a node is ready: a node is ready only once the cluster has
  # formed.
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: nats
  ports:
    - name: client
      port: 4222
      targetPort: client
    - name: cluster
      port: 6222
      targetPort: cluster
    - name: monitor
      port: 8222
      targetPort: monitor
---
# Clients of NATS other than the replicas (which list the three nodes) may use nats:4222.
apiVersion: v1
kind: Service
metadata:
  name: nats
  labels:
    app.kubernetes.io/name: nats
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: nats
  ports:
    - name: client
      port: 4222
      targetPort: client
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: nats
  labels:
    app.kubernetes.io/name: nats
spec:
  serviceName: nats-headless
  replicas: 3
  # All three start together: JetStream needs a quorum (two nodes) before any is healthy.
  podManagementPolicy: Parallel
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: nats
  template:
    metadata:
      labels:
        app.kubernetes.io/name: nats
    spec:
      terminationGracePeriodSeconds: 60
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      # One node per machine where the cluster has the machines: a machine lost takes one
      # node, which the cluster survives.
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: nats
      containers:
        - name: nats
          # The tests run Debian's nats-server 2.9 (tests/tests/e2e); pin the same series.
          image: nats:2.15.1-alpine
          imagePullPolicy: IfNotPresent
          command: ["nats-server"]
          args:
            - --name
            - $(POD_NAME)
            - --jetstream
            - --store_dir
            - /data
            - --http_port
            - "8222"
            - --cluster_name
            - canopy
            - --cluster
            - nats://0.0.0.0:6222
            - --routes
            - nats://nats-0.nats-headless:6222,nats://nats-1.nats-headless:6222,nats://nats-2.nats-headless:6222
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          ports:
            - name: client
              containerPort: 4222
            - name: cluster
              containerPort: 6222
            - name: monitor
              containerPort: 8222
          # SIGTERM stops the node cleanly (it flushes its store).
          #
          # /healthz: 200 once the node's JetStream is current with the cluster; 503 while
          # it catches up, and on every node while the cluster has no quorum.
          # js-enabled-only: 200 as long as JetStream runs on the node (liveness must not
          # restart nodes that merely wait for their peers).
          startupProbe:
            httpGet:
              path: /healthz?js-enabled-only=true
              port: monitor
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /healthz?js-server-only=true
              port: monitor
            periodSeconds: 10
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /healthz?js-enabled-only=true
              port: monitor
            periodSeconds: 30
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: nats
      spec:
        accessModes: ["ReadWriteOnce"]
        # The map's log since the oldest kept snapshot, plus the snapshots (each about the
        # size of an exported map): size it to a few maps plus a day of frames.
        resources:
          requests:
            storage: 20Gi
---
# At most one node down at a time for voluntary disruptions (drains, upgrades): two down
# lose the quorum and ingest stops.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: nats
  labels:
    app.kubernetes.io/name: nats
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: nats
