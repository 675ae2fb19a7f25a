"""2D-3D-S fold 1 (train areas 1, 2, 3, 4, 6; test 5), the paper's setting (table 1).

    python -m data_prep.prepare_2d3ds --data_path RAW --s3dis_path S3DIS --save_path dataset/2d-3d-s
    python -m ep2p_jax.train experiments/fold1.py --workdir runs/fold1

Needs the prepared 2D-3D-S benchmark (README, "Real datasets"); fails with that command when it
is missing. Full model (Swin-S + Fast Point Transformer, 1080x1080, 65,536-point submaps): a GPU
run; its time and memory have not been measured (no GPU here), and this CPU cannot train it. The paper reports
fold 1 recall at (0.1 m, 1 deg) / (0.25 m, 2 deg) / (1 m, 5 deg) in its table 1.

The paper starts the image encoder from a pretrained Swin; this config trains from scratch unless
`model.image.pretrained` names a converted checkpoint (README, "Start from published Swin weights"):

    pip install -e ".[convert]"   # torch, for the conversion only
    python -m ep2p_jax.models.pretrained convert --src swin_small_patch4_window7_224.pth \
        --out pretrained/swin_s_w32.npz --window 32
    python -m ep2p_jax.train experiments/fold1.py --workdir runs/fold1 \
        --config.model.image.pretrained=pretrained/swin_s_w32.npz

The official Swin-S (ImageNet-1K, window 7) has this config's shapes; its bias tables are resized
to the window 32 here. Transformer-SSL's MoBY checkpoint is a Swin-T: add
`--config.model.image.depths="(2,2,6,2)"`. The weights are read when the run starts, never on a
resume. Our LayerScale (model.image.layer_scale = 0.1) scales the pretrained blocks' branches from
the start; `--config.model.image.layer_scale=0.0` keeps the published Swin's function as it is.
"""

from ep2p_jax import config as config_lib


def get_config():
    return config_lib.stanford_2d3ds_config("12346_5", ('1', '2', '3', '4', '6'), ('5',))
