# Full MNIST from a standard torchvision root on disk (root/MNIST/raw/*-ubyte).
kind: mnist        # the boundaries are MNIST digits and their labels
inputs: mnist
source: torchvision
root: ${oc.env:MNIST_ROOT,data}
download: false    # true fetches MNIST into root (never done by the tests)
n_train: 2000
n_test: 400
digits: [0, 1]
