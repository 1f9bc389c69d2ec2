"""Builds the tiny ONNX models the ONNX backend's tests run (real graphs, real runtime).

Usage: onnx_test_models.py OUT_DIR

Each model computes something simple that a test can predict exactly:
  depth.onnx          image [1,3,H,W] -> depth [1,1,H,W] = 0.5 + 2 R + G   (R, G in [0, 1])
  inverse_depth.onnx  image -> inverse [1,1,H,W] = 1 / (0.5 + 2 R + G)
  points.onnx         image -> points [1,H,W,3] = (R, G, 0.5 + 2 R + G), intrinsics [1,3,3] constant
  metric_focal.onnx   image [1,3,32,32] (fixed), f_px [1] -> depth [1,32,32] = (0.5 + 2 R + G) * f_px / 100
  sr_invert.onnx      lr [1,3,16,16] -> hr [1,3,64,64] = nearest x4 of (1 - lr)
  sr_nearest.onnx     lr [1,3,32,32] -> hr [1,3,128,128] = nearest x4 of lr
  sr_blur.onnx        lr [1,3,16,16] -> hr [1,3,64,64] = nearest x4 of a 3x3 box blur (zero padding)
  sr_x2.onnx          lr [1,3,16,16] -> hr [1,3,32,32] (a wrong factor, for the error test)
  depth_f16.onnx      depth.onnx with a float16 image input (a half-precision export's input)
  depth_static.onnx   depth.onnx with a static image input [1,3,32,24] (W 24, H 32)
"""
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = [helper.make_opsetid("", 17)]


def save(graph, path):
    model = helper.make_model(graph, opset_imports=OPSET, producer_name="la3d-tests")
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)


def image_input(name="image", h="H", w="W"):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, 3, h, w])


def linear_depth_nodes(out):
    # depth = 0.5 + 2 R + 1 G + 0 B as a 1x1 convolution.
    weight = numpy_helper.from_array(np.array([2.0, 1.0, 0.0], np.float32).reshape(1, 3, 1, 1), "w_depth")
    bias = numpy_helper.from_array(np.array([0.5], np.float32), "b_depth")
    return [helper.make_node("Conv", ["image", "w_depth", "b_depth"], [out])], [weight, bias]


def depth(out_dir):
    nodes, init = linear_depth_nodes("depth")
    g = helper.make_graph(nodes, "depth", [image_input()],
                          [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, "H", "W"])], init)
    save(g, out_dir / "depth.onnx")


def inverse_depth(out_dir):
    nodes, init = linear_depth_nodes("z")
    nodes.append(helper.make_node("Reciprocal", ["z"], ["inverse"]))
    g = helper.make_graph(nodes, "inverse_depth", [image_input()],
                          [helper.make_tensor_value_info("inverse", TensorProto.FLOAT, [1, 1, "H", "W"])], init)
    save(g, out_dir / "inverse_depth.onnx")


def depth_f16(out_dir):
    nodes, init = linear_depth_nodes("depth")
    nodes.insert(0, helper.make_node("Cast", ["image16"], ["image"], to=TensorProto.FLOAT))
    g = helper.make_graph(nodes, "depth_f16",
                          [helper.make_tensor_value_info("image16", TensorProto.FLOAT16, [1, 3, "H", "W"])],
                          [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, "H", "W"])], init)
    save(g, out_dir / "depth_f16.onnx")


def depth_static(out_dir):
    nodes, init = linear_depth_nodes("depth")
    g = helper.make_graph(nodes, "depth_static", [image_input(h=32, w=24)],
                          [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, 32, 24])], init)
    save(g, out_dir / "depth_static.onnx")


def points(out_dir):
    weight = numpy_helper.from_array(
        np.array([[1, 0, 0], [0, 1, 0], [2, 1, 0]], np.float32).reshape(3, 3, 1, 1), "w_points")
    bias = numpy_helper.from_array(np.array([0.0, 0.0, 0.5], np.float32), "b_points")
    k = numpy_helper.from_array(
        np.array([[[0.9, 0.0, 0.5], [0.0, 1.2, 0.5], [0.0, 0.0, 1.0]]], np.float32), "k_const")
    nodes = [
        helper.make_node("Conv", ["image", "w_points", "b_points"], ["xyz"]),
        helper.make_node("Transpose", ["xyz"], ["points"], perm=[0, 2, 3, 1]),
        helper.make_node("Identity", ["k_const"], ["intrinsics"]),
    ]
    g = helper.make_graph(nodes, "points", [image_input()], [
        helper.make_tensor_value_info("points", TensorProto.FLOAT, [1, "H", "W", 3]),
        helper.make_tensor_value_info("intrinsics", TensorProto.FLOAT, [1, 3, 3]),
    ], [weight, bias, k])
    save(g, out_dir / "points.onnx")


def metric_focal(out_dir):
    nodes, init = linear_depth_nodes("z")
    init.append(numpy_helper.from_array(np.array([0.01], np.float32), "per_100"))
    init.append(numpy_helper.from_array(np.array([1], np.int64), "axis1"))
    nodes += [
        helper.make_node("Mul", ["f_px", "per_100"], ["f_scale"]),
        helper.make_node("Mul", ["z", "f_scale"], ["z_metric"]),
        helper.make_node("Squeeze", ["z_metric", "axis1"], ["depth"]),
    ]
    g = helper.make_graph(nodes, "metric_focal", [
        image_input(h=32, w=32),
        helper.make_tensor_value_info("f_px", TensorProto.FLOAT, [1]),
    ], [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 32, 32])], init)
    save(g, out_dir / "metric_focal.onnx")


def upsample(name_in, name_out, factor):
    scales = numpy_helper.from_array(np.array([1, 1, factor, factor], np.float32), f"scales_{name_out}")
    node = helper.make_node("Resize", [name_in, "", f"scales_{name_out}"], [name_out], mode="nearest")
    return node, scales


def sr(out_dir, name, body, factor=4, tile=16):
    nodes, init = body()
    up, scales = upsample("body", "hr", factor)
    nodes.append(up)
    init.append(scales)
    g = helper.make_graph(nodes, name, [image_input("lr", tile, tile)],
                          [helper.make_tensor_value_info("hr", TensorProto.FLOAT, [1, 3, tile * factor, tile * factor])],
                          init)
    save(g, out_dir / f"{name}.onnx")


def invert_body():
    one = numpy_helper.from_array(np.array([1.0], np.float32), "one")
    return [helper.make_node("Sub", ["one", "lr"], ["body"])], [one]


def identity_body():
    return [helper.make_node("Identity", ["lr"], ["body"])], []


def blur_body():
    w = np.zeros((3, 3, 3, 3), np.float32)
    for c in range(3):
        w[c, c] = 1.0 / 9.0
    weight = numpy_helper.from_array(w, "w_blur")
    return [helper.make_node("Conv", ["lr", "w_blur"], ["body"], pads=[1, 1, 1, 1])], [weight]


def main():
    out_dir = Path(sys.argv[1])
    out_dir.mkdir(parents=True, exist_ok=True)
    depth(out_dir)
    inverse_depth(out_dir)
    depth_f16(out_dir)
    depth_static(out_dir)
    points(out_dir)
    metric_focal(out_dir)
    sr(out_dir, "sr_invert", invert_body)
    sr(out_dir, "sr_blur", blur_body)
    sr(out_dir, "sr_x2", invert_body, factor=2)
    sr(out_dir, "sr_nearest", identity_body, tile=32)


if __name__ == "__main__":
    main()
