"""The OpenCV camera service: a camera that is not ROS, through OpenCV's VideoCapture."""
