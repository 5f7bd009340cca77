# hostpg on Kubernetes with the KubeRay operator: a CPU head pod and autoscaled GPU worker pods
# (one GPU each, the HOPG jobs), all with HOSTPG_HOME on one shared ReadWriteMany volume.
#
#   docker build -f deploy/Dockerfile -t hostpg:0.1.0 .     # then push it where the cluster pulls
#   kubectl create secret generic hostpg-ray-token --from-literal=auth_token=$(openssl rand -hex 32)
#   kubectl apply -f deploy/kuberay-raycluster.yaml
#   kubectl port-forward pod/$(kubectl get pod -l ray.io/cluster=hostpg,ray.io/node-type=head \
#       -o name | cut -d/ -f2) 4200 5000                 # Prefect UI, MLflow UI
#
# The head pod holds two containers sharing its network and /tmp/ray: the Ray head, and
# `hostpg-control`, which runs the Prefect server and MLflow server on the pod's loopback
# (deploy/services.sh), registers the deployments of deploy/prefect.yaml and runs the Prefect
# worker of pool `hostpg-process`. Flow runs are Ray drivers on the head node; their HOPG jobs
# request num_gpus=1 (flows/hopg_jobs.py), so the autoscaler adds GPU pods for them.
#
# Ray token authentication is set by hand (works with any KubeRay version; with KubeRay >= 1.5.1
# `spec.authOptions: {mode: token}` can generate the Secret instead, but then the control
# container still needs RAY_AUTH_TOKEN from that Secret).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: hostpg-data
spec:
  # Shared by every pod: needs a ReadWriteMany class (NFS, EFS, Filestore, CephFS, ...).
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 500Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: hostpg-services
spec:
  # Prefect's and MLflow's SQLite files: local block storage, one writer pod (SQLite and NFS
  # do not mix).
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: hostpg
spec:
  rayVersion: "2.61.0"          # the version deploy/Dockerfile installs
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      num-gpus: "0"             # HOPG jobs (num_gpus=1) only land on GPU workers
    template:
      spec:
        containers:
          - name: ray-head
            image: hostpg:0.1.0
            imagePullPolicy: IfNotPresent
            env: &ray-env
              - name: HOSTPG_HOME
                value: /data/hostpg
              - name: RAY_AUTH_MODE
                value: token
              - name: RAY_AUTH_TOKEN
                valueFrom:
                  secretKeyRef: {name: hostpg-ray-token, key: auth_token}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              requests: {cpu: "8", memory: 32Gi}
              limits: {cpu: "8", memory: 32Gi}
            volumeMounts:
              - {name: data, mountPath: /data}
              - {name: ray-tmp, mountPath: /tmp/ray}
              - {name: shm, mountPath: /dev/shm}
          - name: hostpg-control
            image: hostpg:0.1.0
            imagePullPolicy: IfNotPresent
            workingDir: /opt/hostpg
            env:
              - name: HOSTPG_HOME
                value: /data/hostpg
              - name: HOSTPG_REPO       # prefect.yaml's pull step: the code inside the image
                value: /opt/hostpg
              - name: HOSTPG_RAY_ADDRESS
                value: "127.0.0.1:6379"
              - name: HOSTPG_PREFECT_API_URL
                value: http://127.0.0.1:4200/api
              - name: PREFECT_API_URL
                value: http://127.0.0.1:4200/api
              - name: HOSTPG_MLFLOW_TRACKING_URI
                value: http://127.0.0.1:5000
              - name: RAY_AUTH_MODE
                value: token
              - name: RAY_AUTH_TOKEN
                valueFrom:
                  secretKeyRef: {name: hostpg-ray-token, key: auth_token}
            command: [bash, -c]
            args:
              - |
                set -euo pipefail
                # Servers on loopback, their SQLite on the hostpg-services volume.
                HOSTPG_HOME=/var/lib/hostpg-services HOSTPG_SERVICES="prefect mlflow" deploy/services.sh up >/dev/null
                until ray status --address "$HOSTPG_RAY_ADDRESS" 2>/dev/null | grep '^Active:' >/dev/null; do sleep 5; done
                prefect work-pool inspect hostpg-process >/dev/null 2>&1 ||
                  prefect work-pool create hostpg-process --type process
                prefect --no-prompt deploy --all --prefect-file deploy/prefect.yaml ||
                  echo "hostpg-control: prefect deploy failed (see above); starting the worker anyway" >&2
                exec prefect worker start --pool hostpg-process --type process
            resources:
              requests: {cpu: "2", memory: 8Gi}
              limits: {cpu: "4", memory: 8Gi}
            volumeMounts:
              - {name: data, mountPath: /data}
              - {name: ray-tmp, mountPath: /tmp/ray}     # the Ray driver finds the raylet's sockets
              - {name: shm, mountPath: /dev/shm}
              - {name: services, mountPath: /var/lib/hostpg-services}
        volumes:
          - name: data
            persistentVolumeClaim: {claimName: hostpg-data}
          - name: services
            persistentVolumeClaim: {claimName: hostpg-services}
          - name: ray-tmp
            emptyDir: {}
          - name: shm                   # Ray's object store; the 64 MB default is too small
            emptyDir: {medium: Memory, sizeLimit: 8Gi}
  workerGroupSpecs:
    - groupName: gpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
      rayStartParams: {}          # KubeRay passes --num-gpus from the nvidia.com/gpu limit
      template:
        spec:
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: hostpg:0.1.0
              imagePullPolicy: IfNotPresent
              env: *ray-env
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi, nvidia.com/gpu: 1}
              volumeMounts:
                - {name: data, mountPath: /data}
                - {name: shm, mountPath: /dev/shm}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: hostpg-data}
            - name: shm
              emptyDir: {medium: Memory, sizeLimit: 4Gi}
  autoscalerOptions:            # after the head group: it reuses the head's env (the token)
    idleTimeoutSeconds: 600     # GPU pods go away 10 min after the last HOPG job
    env: *ray-env
