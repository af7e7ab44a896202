# The paper's run (experiment=vidihand_paper, docs/reproducing.md) as a KubeRay RayJob: KubeRay
# creates the Ray cluster below, submits the entrypoint as a Ray job (its driver runs on the
# head), and deletes the cluster when the job ends. docs/cluster.md#launching-on-a-cluster.
#
#   kubectl apply -f deploy/kuberay/rayjob-vidihand-paper.yaml
#   kubectl get rayjob vidihand-paper              # JOB STATUS, DEPLOYMENT STATUS
#   kubectl logs -f job/vidihand-paper             # the submitter: follows the driver's output
#
# Replace REGISTRY/vidihand:cuda (deploy/Dockerfile), the bucket (s3://vidihand-runs) and the
# volume claim holding the datasets and models. The run tree lives in the bucket, so a new
# submission (or KubeRay's retry, backoffLimit) resumes where the last one stopped.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: vidihand-paper
spec:
  # The driver: the pipeline's default Ray setting joins the job's cluster (pipeline/ray_job.py).
  entrypoint: >-
    python -m pipeline run experiment=vidihand_paper
    paths.root=s3://vidihand-runs/vidihand_paper
    paths.datasets.egodex=/data/egodex paths.datasets.arctic=/data/arctic
    paths.datasets.hot3d=/data/hot3d_clips paths.datasets.hoi4d=/data/hoi4d
    hand_model.path=/models/mano backbone.path=/models/Wan2.1-VACE-1.3B-diffusers
  # The job-level runtime env; the pipeline adds only what this does not set. No working_dir:
  # the image holds the code (/app). Credentials are not put here (Ray shows a job's runtime
  # env in its dashboard): the pods read them from the secret below.
  runtimeEnvYAML: |
    env_vars:
      AWS_REGION: us-east-1
  shutdownAfterJobFinishes: true   # delete the Ray cluster when the job ends
  ttlSecondsAfterFinished: 600     # ... 10 minutes later, to read its logs first
  backoffLimit: 2                  # a failed job is resubmitted on a fresh cluster: it resumes from the bucket
  rayClusterSpec:
    rayVersion: "2.61.0"           # requirements/lock.txt
    enableInTreeAutoscaling: true  # 4 GPU nodes for Stage 1a (32 GPUs), 1 for Stage 1b, the decoder and extract
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"              # the head runs the driver and Ray's own services, no work items
        dashboard-host: 0.0.0.0
      template:
        spec:
          containers:
            - name: ray-head
              image: REGISTRY/vidihand:cuda
              resources:
                requests: {cpu: "8", memory: 32Gi}
                limits: {cpu: "8", memory: 32Gi}
              envFrom:
                - secretRef: {name: vidihand-bucket}   # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY (or use IRSA)
              volumeMounts:
                - {name: data, mountPath: /data, readOnly: true}
                - {name: models, mountPath: /models, readOnly: true}
                - {name: scratch, mountPath: /scratch}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: vidihand-data, readOnly: true}
            - name: models
              persistentVolumeClaim: {claimName: vidihand-models, readOnly: true}
            - name: scratch
              emptyDir: {}
    workerGroupSpecs:
      # Sized for the paper's phases: Stage 1a on 32 GPUs (finetune.phase_workers.joint), Stage 1b
      # and the decoder on 8, encode / extract / predict on 8 actors with a GPU each.
      - groupName: gpu-8x
        replicas: 4
        minReplicas: 1
        maxReplicas: 4
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: REGISTRY/vidihand:cuda
                resources:
                  requests: {cpu: "64", memory: 480Gi, nvidia.com/gpu: "8"}
                  limits: {cpu: "64", memory: 480Gi, nvidia.com/gpu: "8"}
                envFrom:
                  - secretRef: {name: vidihand-bucket}
                volumeMounts:
                  - {name: data, mountPath: /data, readOnly: true}
                  - {name: models, mountPath: /models, readOnly: true}
                  - {name: scratch, mountPath: /scratch}   # node-local: staged inputs, the feature cache
                  - {name: shm, mountPath: /dev/shm}
            volumes:
              - name: data
                persistentVolumeClaim: {claimName: vidihand-data, readOnly: true}
              - name: models
                persistentVolumeClaim: {claimName: vidihand-models, readOnly: true}
              - name: scratch
                emptyDir: {sizeLimit: 1Ti}
              - name: shm
                emptyDir: {medium: Memory, sizeLimit: 64Gi}
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
