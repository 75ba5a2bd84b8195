# NVIDIA nodes: one nvidia.com/gpu per worker. The wgpu (Vulkan) image needs the graphics
# capability from the NVIDIA container toolkit; the CUDA image works with compute,utility.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target:
      kind: Job
      name: x0-workers
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
        value: 1
      - op: add
        path: /spec/template/spec/containers/0/env
        value:
          - name: NVIDIA_DRIVER_CAPABILITIES
            value: compute,utility,graphics
          - name: X0_BACKEND
            value: wgpu
