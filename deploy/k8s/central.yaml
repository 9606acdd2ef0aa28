# Example: the central side of one bridge (b01) on Kubernetes. One pod holds the router and the four
# central services so they share /dev/shm (an in-memory emptyDir) and reach the router on localhost.
# Piers connect to the LoadBalancer on 7448 with TLS + mTLS (certificates in the Secret bridgecam-tls,
# created from your CA: kubectl create secret generic bridgecam-tls --from-file=ca.pem --from-file=router.pem
# --from-file=router.key). Not applied anywhere in CI; checked for YAML syntax only.
apiVersion: v1
kind: ConfigMap
metadata:
  name: bridgecam-b01
data:
  site.toml: |
    # put the bridge's site configuration here (docs/site-config.md)
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bridgecam-central-b01
  labels: {app: bridgecam, bridge: b01}
spec:
  replicas: 1            # one instance per bridge: the store's journal and the view are single-writer
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: bridgecam, bridge: b01}
  template:
    metadata:
      labels: {app: bridgecam, bridge: b01}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      volumes:
        - name: site
          configMap: {name: bridgecam-b01}
        - name: tls
          secret: {secretName: bridgecam-tls, defaultMode: 0400}
        - name: dshm
          emptyDir: {medium: Memory, sizeLimit: 1Gi}
      containers:
        - name: router
          image: bridgecam-detect:0.2.0
          args: [router, --config, /opt/bridgecam/deploy/profiles/central.json5]
          ports: [{containerPort: 7448, name: zenoh-tls}]
          volumeMounts:
            - {name: tls, mountPath: /etc/bridgecam/tls, readOnly: true}
            - {name: dshm, mountPath: /dev/shm}
        - name: detect
          image: bridgecam-detect:0.2.0
          args: [detect, /etc/bridgecam/site.toml, --connect, tcp/127.0.0.1:7447]
          volumeMounts: &mounts
            - {name: site, mountPath: /etc/bridgecam/site.toml, subPath: site.toml, readOnly: true}
            - {name: dshm, mountPath: /dev/shm}
        - name: compensate
          image: bridgecam-compensate:0.2.0
          args: [compensate, /etc/bridgecam/site.toml, --connect, tcp/127.0.0.1:7447]
          volumeMounts: *mounts
        - name: store
          image: bridgecam-store:0.2.0
          args: [store, /etc/bridgecam/site.toml, --connect, tcp/127.0.0.1:7447,
                 --root, s3://bridgecam-data/prod, --s3-endpoint, https://minio.example.net:9000]
          envFrom:
            - secretRef: {name: bridgecam-s3}     # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY
          volumeMounts: *mounts
        - name: view
          image: bridgecam-view:0.2.0
          args: [view, /etc/bridgecam/site.toml, --connect, tcp/127.0.0.1:7447, --sink, serve, --grpc-port, "9876"]
          ports: [{containerPort: 9876, name: rerun-grpc}]
          resources:
            limits: {memory: 1Gi}   # rerun gRPC server buffer (server_memory_limit) + headroom
          volumeMounts: *mounts
---
apiVersion: v1
kind: Service
metadata:
  name: bridgecam-central-b01
spec:
  type: LoadBalancer
  selector: {app: bridgecam, bridge: b01}
  ports:
    - {name: zenoh-tls, port: 7448, targetPort: 7448}
---
apiVersion: v1
kind: Service
metadata:
  name: bridgecam-view-b01
spec:
  type: ClusterIP          # reach it with: kubectl port-forward svc/bridgecam-view-b01 9876
  selector: {app: bridgecam, bridge: b01}
  ports:
    - {name: rerun-grpc, port: 9876, targetPort: 9876}
