// UniK3D for Blender: a Flamenco 3 job type that turns a video into an animated metric 3D shot.
//
// Install: copy this file into the `scripts` folder next to the flamenco-manager executable
// (create it if needed) and restart the Manager; "UniK3D Shot" then appears among the job types.
// Stages:
//   1. Infer (task type "unik3d"): one task per chunk of frames (frameChunker), running
//      `python -m model frames` from the extension folder on the runtime's interpreter (torch,
//      no Blender needed) into the predictions folder. A task run again skips the frames
//      already there; with a locked lens, one Lens task runs first.
//   2. Build (task type "blender"): after every Infer task, `python -m unik3d_blender VIDEO
//      --from-predictions CACHE` inside Blender, writing the .blend (its PC2 cache beside it).
// Workers that should run inference list "unik3d" in the task_types of flamenco-worker.yaml.
//
// Plain JavaScript for the Manager's embedded engine: no modules, no async.

const JOB_TYPE = {
    label: "UniK3D Shot",
    description: "Video frames → UniK3D predictions on the farm, then the shot's .blend",
    settings: [
        { key: "video", type: "string", subtype: "file_path", required: true,
          description: "The movie file; frame N is its N-th frame (1-based)" },
        { key: "frames", type: "string", required: true,
          eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
          description: "Video frames of the shot, one run: A-B (e.g. 1-240)" },
        { key: "chunk_size", type: "int32", default: 10, propargs: { min: 1, max: 1000 },
          description: "Frames per Infer task (each task loads the network once)" },
        { key: "cache_dir", type: "string", subtype: "dir_path", required: true,
          description: "Shared folder for the per-frame predictions (frame_NNNNNN.npz)" },
        { key: "output_blend", type: "string", subtype: "file_path", required: true,
          description: "The shot's .blend; its PC2 cache goes beside it" },
        { key: "weights", type: "string", subtype: "file_path", default: "",
          description: "UniK3D checkpoint; empty: the bundled demo model" },
        { key: "resolution_level", type: "int32", default: 9, propargs: { min: 0, max: 9 },
          description: "Network input size, 0-9" },
        { key: "precision", type: "string", choices: ["exact", "fast"], default: "exact",
          description: "exact: fp32; fast: fp16 on CUDA, bf16 on CPUs that have it" },
        { key: "device", type: "string", default: "cuda",
          description: "Where the network runs on Infer workers: cpu, cuda, cuda:N, mps" },
        { key: "lock_lens", type: "bool", default: false,
          description: "One lens for the whole shot, estimated once by a Lens task" },
        { key: "lens_samples", type: "int32", default: 5, propargs: { min: 1, max: 1000 },
          description: "Frames the locked lens is estimated from" },
        { key: "stabilise", type: "string", choices: ["off", "scale", "scale+lens"], default: "off",
          description: "Align each frame's scale (and lens) to its neighbours" },
        { key: "fuse_every", type: "int32", default: 0, propargs: { min: 0 },
          description: "Fuse every N-th frame into one world-space cloud; 0: no fused cloud" },
        { key: "fuse_voxel", type: "float", default: 0.02, propargs: { min: 0.0001 },
          description: "The fused cloud's voxel in metres" },
        { key: "fuse_mesh", type: "bool", default: false,
          description: "Also a mesh of the fused surface" },
        { key: "tracked_blend", type: "string", subtype: "file_path", default: "",
          description: "Build in this .blend (the one with the tracked camera)" },
        { key: "along_camera", type: "string", default: "",
          description: "Follow this animated camera of the tracked .blend" },
        { key: "runtime_python", type: "string", required: true,
          description: "Python with torch on the Infer workers (the managed runtime's env/bin/python)" },
        { key: "extension_dir", type: "string", subtype: "dir_path", required: true,
          description: "Shared folder holding the extension's model/ and unik3d_blender/" },
        { key: "blender_cmd", type: "string", default: "{blender}",
          description: "Blender for the Build task (the Manager's {blender} variable)" },
        { key: "build_with", type: "string", choices: ["blender", "python"], default: "blender",
          description: "python: blender_cmd is a Python with the bpy module instead of Blender" },
    ]
};

function compileJob(job) {
    const settings = job.settings;
    checkSettings(settings);
    const launcher = path.join(settings.extension_dir, "unik3d_blender", "farm", "launch.py");

    let lensTask = null;
    if (settings.lock_lens) {
        lensTask = author.Task("unik3d-lens", "unik3d");
        lensTask.addCommand(author.Command("exec", {
            exe: settings.runtime_python,
            args: [launcher, "model", "frames", settings.video, "--frames", settings.frames,
                   "--lens-only"].concat(modelArgs(settings)),
        }));
        job.addTask(lensTask);
    }

    const inferTasks = [];
    for (const chunk of frameChunker(settings.frames, settings.chunk_size)) {
        const task = author.Task(`unik3d-infer-${chunk}`, "unik3d");
        task.addCommand(author.Command("exec", {
            exe: settings.runtime_python,
            args: [launcher, "model", "frames", settings.video, "--frames", chunk]
                .concat(modelArgs(settings)),
        }));
        if (lensTask) {
            task.addDependency(lensTask);
        }
        job.addTask(task);
        inferTasks.push(task);
    }

    const buildTask = author.Task("unik3d-build", "blender");
    const shot = [launcher];
    if (settings.build_with == "blender") {
        shot.unshift("-b", "--factory-startup", "--python-exit-code", "1", "--python");
        shot.push("--");
    }
    buildTask.addCommand(author.Command("exec", {
        exe: settings.blender_cmd,
        args: shot.concat(["unik3d_blender"], shotArgs(settings)),
    }));
    for (const task of inferTasks) {
        buildTask.addDependency(task);
    }
    job.addTask(buildTask);
}

// A shot is one run of frames: a gap would leave frames out of its point cache.
function checkSettings(settings) {
    if (!/^\s*\d+\s*-\s*\d+\s*$/.test(settings.frames) && !/^\s*\d+\s*$/.test(settings.frames)) {
        throw `frames "${settings.frames}": a shot is one run of frames, A-B (e.g. 1-240)`;
    }
    if (!(settings.chunk_size >= 1)) {
        throw `chunk_size ${settings.chunk_size}: must be 1 or more`;
    }
    if (settings.along_camera && !settings.tracked_blend) {
        throw "along_camera needs tracked_blend (the .blend that has the camera)";
    }
}

function modelArgs(settings) {
    const args = ["--out", settings.cache_dir,
                  "--resolution-level", String(settings.resolution_level),
                  "--device", settings.device, "--precision", settings.precision];
    if (settings.weights) {
        args.push("--weights", settings.weights);
    }
    if (settings.lock_lens) {
        args.push("--lock-lens", "--lens-frames", settings.frames,
                  "--lens-samples", String(settings.lens_samples));
    }
    return args;
}

function shotArgs(settings) {
    const args = [settings.video, "--from-predictions", settings.cache_dir,
                  "--frames", settings.frames, "--stabilise", settings.stabilise];
    if (settings.tracked_blend) {
        args.push("--open", settings.tracked_blend);
    }
    if (settings.along_camera) {
        args.push("--along-camera", settings.along_camera);
    }
    if (settings.fuse_every > 0) {
        args.push("--fuse", String(settings.fuse_every), "--fuse-voxel", String(settings.fuse_voxel));
        if (settings.fuse_mesh) {
            args.push("--fuse-mesh");
        }
    }
    args.push("-o", settings.output_blend);
    return args;
}
