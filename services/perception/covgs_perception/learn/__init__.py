"""CoVGS-IL task functions: features, graph instances, encoder/selector, training, evaluation.

No Zenoh in here: the perception and trainer services are built on top of this library.

Modules:
    features    ORB keypoints and the image patches around them (one camera image at a time).
    graphs      graph structures of the constraint kinds, instance enumeration and psi errors.
    nn          the learnable parts: node encoder, message passing encoder E_k, selector U_k,
                part scorers for pruning, the task function T_k.
    model       TaskModel: load a model file and select constraints on camera images.
    stereo      the two views' picks chosen together by their epipolar geometry.
    data        datasets, cached preparation (ORB, patches, optical-flow tracks) and sampling.
    objectives  the VGS-IL frame-order objective and the CoVGS-IL similarity objective.
    train       TrainConfig and train(): Algorithm 1 of the paper with checkpoints.
    evaluate    Acc / ConAcc of selection against ground truth, baselines, the report.
    bench       selection speed against N and full training time.
"""
