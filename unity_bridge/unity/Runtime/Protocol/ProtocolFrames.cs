using System;

namespace Comanip.Headset.Protocol
{
    /// <summary>A position or vector as doubles (no UnityEngine here, so the maths is testable under mono).</summary>
    public struct Vec3d
    {
        public double X, Y, Z;

        public Vec3d(double x, double y, double z)
        {
            X = x;
            Y = y;
            Z = z;
        }

        public override string ToString()
        {
            return "(" + X + ", " + Y + ", " + Z + ")";
        }
    }

    /// <summary>A unit quaternion (x, y, z, w) as doubles.</summary>
    public struct Quatd
    {
        public double X, Y, Z, W;

        public Quatd(double x, double y, double z, double w)
        {
            X = x;
            Y = y;
            Z = z;
            W = w;
        }

        public static readonly Quatd Identity = new Quatd(0, 0, 0, 1);

        /// <summary>Rotate <paramref name="v"/> by this quaternion (v' = q v q*).</summary>
        public Vec3d Rotate(Vec3d v)
        {
            // t = 2 (q_vec x v); v' = v + w t + q_vec x t
            double tx = 2 * (Y * v.Z - Z * v.Y);
            double ty = 2 * (Z * v.X - X * v.Z);
            double tz = 2 * (X * v.Y - Y * v.X);
            return new Vec3d(
                v.X + W * tx + (Y * tz - Z * ty),
                v.Y + W * ty + (Z * tx - X * tz),
                v.Z + W * tz + (X * ty - Y * tx));
        }

        public override string ToString()
        {
            return "(" + X + ", " + Y + ", " + Z + ", " + W + ")";
        }
    }

    /// <summary>A rigid pose: position and orientation in one frame.</summary>
    public struct Pose3d
    {
        public Vec3d Position;
        public Quatd Orientation;

        public Pose3d(Vec3d position, Quatd orientation)
        {
            Position = position;
            Orientation = orientation;
        }

        /// <summary>A point given in this pose's local frame, expressed in the parent frame.</summary>
        public Vec3d TransformPoint(Vec3d local)
        {
            Vec3d r = Orientation.Rotate(local);
            return new Vec3d(Position.X + r.X, Position.Y + r.Y, Position.Z + r.Z);
        }
    }

    /// <summary>
    /// The ONLY place the protocol frame meets Unity's (mirrors protocols/frames.py).
    /// Protocol: right-handed, z up, x forward, y left, metres. Unity: left-handed, y up, z forward,
    /// x right. Position: unity = (-y, z, x). The map is a reflection, so a rotation by theta about
    /// an axis becomes a rotation by -theta about the mapped axis: the quaternion's vector part is
    /// mapped and negated, unity q = (qy, -qz, -qx, qw).
    /// </summary>
    public static class ProtocolFrames
    {
        public static Vec3d PositionToUnity(Vec3d p)
        {
            return new Vec3d(-p.Y, p.Z, p.X);
        }

        public static Vec3d PositionFromUnity(Vec3d u)
        {
            return new Vec3d(u.Z, -u.X, u.Y);
        }

        public static Quatd QuaternionToUnity(Quatd q)
        {
            return new Quatd(q.Y, -q.Z, -q.X, q.W);
        }

        public static Quatd QuaternionFromUnity(Quatd u)
        {
            return new Quatd(-u.Z, u.X, -u.Y, u.W);
        }

        /// <summary>A protocol pose (or rigid transform) in Unity's frame; a change of basis maps transforms the same way.</summary>
        public static Pose3d PoseToUnity(Pose3d p)
        {
            return new Pose3d(PositionToUnity(p.Position), QuaternionToUnity(p.Orientation));
        }

        public static Pose3d FromMsg(PoseMsg pose)
        {
            return new Pose3d(
                new Vec3d(pose.Position.X, pose.Position.Y, pose.Position.Z),
                new Quatd(pose.Orientation.X, pose.Orientation.Y, pose.Orientation.Z, pose.Orientation.W));
        }

        /// <summary>A PoseInFrame from the wire as a Unity pose; a zero quaternion (never valid) becomes identity.</summary>
        public static Pose3d ToUnity(PoseInFrameMsg msg)
        {
            Pose3d p = FromMsg(msg.Pose);
            Quatd q = p.Orientation;
            double norm = Math.Sqrt(q.X * q.X + q.Y * q.Y + q.Z * q.Z + q.W * q.W);
            p.Orientation = norm > 1e-9 ? new Quatd(q.X / norm, q.Y / norm, q.Z / norm, q.W / norm) : Quatd.Identity;
            return PoseToUnity(p);
        }
    }
}
