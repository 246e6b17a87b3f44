"""A workspace small enough for flow tests: 2 classes, 160x120 images, a tiny detector."""

TINY_PARAMS = {
    "seed": {"classes": ["apple", "lime"], "instances_per_class": 6, "unknown_kinds": 2,
             "unknown_images_per_kind": 1, "test_fraction": 0.25},
    "sim": {"image_width": 160, "image_height": 120},
    "model": {"min_size": 96, "max_size": 128, "head_channels": 16,
              "rpn_pre_nms_top_n_train": 100, "rpn_post_nms_top_n_train": 50,
              "rpn_pre_nms_top_n_test": 50, "rpn_post_nms_top_n_test": 25,
              "box_batch_size_per_image": 16, "rpn_batch_size_per_image": 32},
    "train": {"time_budget_s": 6.0, "batch_size": 2, "warmup_steps": 2, "eval_every_s": 3.0,
              "checkpoint_every_s": 3.0, "num_threads": 1},
    "registry": {"base_min_map50": 0.0},
}
