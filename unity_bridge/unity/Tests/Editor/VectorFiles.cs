using System;
using System.IO;
using Newtonsoft.Json.Linq;
using NUnit.Framework;

namespace Comanip.Headset.Tests
{
    /// <summary>
    /// Finds the shared test vectors in protocols/vectors/ (the files the Python tests read).
    /// run-mono.sh sets COMANIP_VECTORS_DIR, and then a missing file is a failure. Inside a Unity
    /// project the package usually sits outside the comanip checkout: the tests look upwards from
    /// the working directory and the assembly, and are ignored (not passed) when nothing is found.
    /// </summary>
    public static class VectorFiles
    {
        public const string EnvVar = "COMANIP_VECTORS_DIR";

        public static JObject Load(string name)
        {
            return JObject.Parse(File.ReadAllText(Path.Combine(Directory(), name)));
        }

        public static string Directory()
        {
            string fromEnv = Environment.GetEnvironmentVariable(EnvVar);
            if (!string.IsNullOrEmpty(fromEnv))
            {
                if (!File.Exists(Path.Combine(fromEnv, "messages.json")))
                    Assert.Fail(EnvVar + "=" + fromEnv + " does not contain messages.json");
                return fromEnv;
            }
            foreach (string start in new[] { Environment.CurrentDirectory, AppDomain.CurrentDomain.BaseDirectory })
            {
                var dir = new DirectoryInfo(start);
                while (dir != null)
                {
                    string candidate = Path.Combine(Path.Combine(dir.FullName, "protocols"), "vectors");
                    if (File.Exists(Path.Combine(candidate, "messages.json")))
                        return candidate;
                    dir = dir.Parent;
                }
            }
            Assert.Ignore("protocols/vectors not found; set " + EnvVar + " to the comanip checkout's protocols/vectors");
            return null;
        }
    }
}
